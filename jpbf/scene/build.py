"""Building a validated scene into arrays: the lattice, meshes, masses, groups, events and
gravity keys, and the static `Config` apart from the differentiable `Params`."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from jpbf.errors import GeometryError, SceneError
from jpbf.physics import events, kernels
from jpbf.physics.state import (
    Config,
    Params,
    State,
    lattice_constants,
)
from jpbf.scene.meshes import (
    density_field,
    load_meshes,
    mesh_field,
    mesh_particles,
    resolve_path,
    transform_matrix,
)
from jpbf.scene.schema import Scene, check_resolution


def lattice_box(box_min, box_max, spacing) -> np.ndarray:
    """Lattice points min + spacing/2 + i·spacing inside a box, float64 [M, dim]."""
    box_min, box_max = np.asarray(box_min, float), np.asarray(box_max, float)
    counts = np.floor((box_max - box_min) / spacing + 1e-6).astype(int)
    axes = [box_min[d] + spacing * (0.5 + np.arange(counts[d])) for d in range(len(counts))]
    return np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, len(counts))


def akinci_volumes(points: np.ndarray, kernel_radius: float) -> np.ndarray:
    """Akinci et al. (2012) boundary volumes V_b = 1/Σ_k W(x_b − x_k) over static points."""
    from scipy.spatial import cKDTree

    tree = cKDTree(points)
    pairs = tree.query_pairs(kernel_radius, output_type="ndarray")
    dim = points.shape[1]
    w = (
        kernels.poly6_constant(dim, kernel_radius)
        * (kernel_radius**2 - np.sum((points[pairs[:, 0]] - points[pairs[:, 1]]) ** 2, axis=1)) ** 3
    )
    total = np.full(len(points), kernels.poly6_constant(dim, kernel_radius) * kernel_radius**6)
    np.add.at(total, pairs[:, 0], w)
    np.add.at(total, pairs[:, 1], w)
    return 1.0 / total


@dataclasses.dataclass(frozen=True)
class Built:
    """A scene made into arrays: what `rollout` needs, plus group labels for output."""

    state: State
    params: Params
    config: Config
    groups: dict  # name -> [N] bool mask (host NumPy)


def build(scene: Scene, dtype: str = "float32") -> Built:
    """Seed particles on the lattice and derive masses, Params and Config."""
    data = scene.data
    check_resolution(data, dtype)
    lattice = lattice_constants(
        data["dim"], data["particles"]["spacing"], data["solver"]["kernel_radius"]
    )
    scene_bodies = bodies_of(data)
    seeded = seed(data, scene_bodies)
    fluid_mass = data["physics"]["rest_density"] / lattice.kernel_sum
    mass = np.concatenate(
        [np.full(seeded.n_fluid, fluid_mass), static_masses(data, seeded, lattice)]
    )
    config = config_of(data, dtype, has_static=bool(seeded.static.any()), bodies=scene_bodies)
    params = params_of(data, dtype)
    state = State(
        position=jnp.asarray(seeded.positions, dtype),
        velocity=jnp.zeros(seeded.positions.shape, dtype),
        mass=jnp.asarray(mass, dtype),
        static=jnp.asarray(seeded.static),
        leaks=jnp.asarray(0, jnp.int32) if scene_bodies else None,
    )
    if data.get("events") or data.get("gravity_keys") or data.get("motion"):
        state, params = attach_events(
            state, params, data, seeded.groups, fluid_mass, dtype, config.substeps
        )
    if data.get("motion"):
        state, params = attach_motion(state, params, data, seeded.groups, dtype, scene_bodies)
    if any(b.density is not None for b in scene_bodies):
        # A density map counts the continuum, not the seed's lattice: settle the seed
        # against it so that it starts at rest (docs/boundaries.md, "The first step").
        from jpbf.physics import solver

        state = solver.settle(params, state, config)
    return Built(state=state, params=params, config=config, groups=seeded.groups)


def bodies_of(data: dict) -> tuple:
    """The scene's implicit bodies (`jpbf.physics.bodies.Body`): every `[[static]]` box and every
    container, obstacle or sheet mesh whose `boundary` is `implicit`, in that order."""
    from jpbf.physics import bodies as bodies_mod

    moving = {entry["group"]: g for g, entry in enumerate(data.get("motion", []))}
    found = []
    for i, box in enumerate(data["static"]):
        if box.get("boundary") == "implicit":
            name = box["name"] or f"static{i}"
            found.append(bodies_mod.box_body(name, box["min"], box["max"], moving.get(name, -1)))
    try:
        overlaps = bodies_mod.box_overlaps(found)
    except ValueError as err:
        raise SceneError(f"[[static]]: {err}") from None
    found = [dataclasses.replace(b, overlaps=o) for b, o in zip(found, overlaps)]
    spacing = data["particles"]["spacing"]
    h = data["solver"]["kernel_radius"]
    # What a mesh's density map leaves to others where the mesh does not move: the lattice
    # beyond the domain's walls (when they count it) and the static boxes' own cells.
    walls = data["domain"]["walls"] == "boundary"
    elsewhere = (
        (data["domain"]["min"], data["domain"]["max"]) if walls else None,
        tuple(
            (np.subtract(b.center, b.half), np.add(b.center, b.half)) for b in found if b.motion < 0
        ),
    )
    for i, entry in enumerate(data.get("mesh", [])):
        if entry["role"] == "fluid" or entry["boundary"] != "implicit":
            continue
        label = f"mesh[{i}] ('{entry['file']}')"
        name = entry["name"] or f"mesh{i}"
        try:
            parts = [(g, [m for _, m in members]) for g, members in mesh_groups(entry, i)]
        except GeometryError as err:
            raise SceneError(
                f"{label}: {err}" if not str(err).startswith(label) else str(err)
            ) from None
        default = 0.0 if entry["role"] == "sheet" else h
        thickness = entry["thickness"] if entry["thickness"] is not None else default
        # Half a spacing by default: at a concave edge the trilinear read of a field at
        # the spacing falls to a quarter spacing where the lattice is half a spacing off.
        cell = entry["map_cell"] or 0.5 * spacing
        for group, members in parts:
            field = mesh_field(
                members, entry["role"] == "sheet", cell, thickness + h + 2 * cell, label
            )
            mapped = entry["role"] != "sheet" and entry["density"] == "map"
            motion = moving.get(group, moving.get(name, -1))
            density = (
                density_field(
                    field, entry["role"], thickness, spacing, h, *elsewhere if motion < 0 else ()
                )
                if mapped
                else None
            )
            found.append(
                bodies_mod.Body(
                    name=group,
                    shape="mesh",
                    role=entry["role"],
                    thickness=float(thickness),
                    motion=motion,
                    field=field,
                    density=density,
                    bounds=(
                        tuple(np.min([m.bounds[0] for m in members], axis=0).tolist()),
                        tuple(np.max([m.bounds[1] for m in members], axis=0).tolist()),
                    ),
                    hull=tuple(
                        tuple(p)
                        for p in _hull_points(
                            np.concatenate([m.vertices for m in members])
                        ).tolist()
                    ),
                )
            )
    return tuple(found)


@dataclasses.dataclass(frozen=True)
class Seeded:
    """The scene's particles on the lattice: fluid first, then static, with group masks."""

    positions: np.ndarray  # [N, dim]
    static: np.ndarray  # [N] bool
    groups: dict  # name -> [N] bool
    n_fluid: int


def seed(data: dict, scene_bodies: tuple = ()) -> Seeded:
    """Lattice points of every box and mesh; fluid overlapped by static particles dropped,
    fluid within half a spacing of an implicit body dropped, and fluid kept half a spacing
    inside boundary walls."""
    dim, spacing = data["dim"], data["particles"]["spacing"]
    static_points = [
        lattice_box(b["min"], b["max"], spacing)
        if b.get("boundary") != "implicit"
        else np.zeros((0, dim))
        for b in data["static"]
    ]
    fluid_points = [lattice_box(b["min"], b["max"], spacing) for b in data["fluid"]]
    mesh_static, mesh_fluid = mesh_points(data) if data.get("mesh") else ([], [])
    static_points += [p for _, p in mesh_static]
    fluid_points += [p for _, p in mesh_fluid]
    static_all = np.concatenate(static_points) if static_points else np.zeros((0, dim))
    if len(static_all):
        # Where a fluid box overlaps a static one, the static particles win (meshes: no
        # fluid within a spacing of the shell).
        from scipy.spatial import cKDTree

        tree = cKDTree(static_all)
        gap = 0.99 * spacing if data.get("mesh") else 0.5 * spacing
        fluid_points = [p[tree.query(p)[0] > gap] if len(p) else p for p in fluid_points]
    if scene_bodies:
        fluid_points = [_outside_bodies(p, scene_bodies, spacing) for p in fluid_points]
    fluid_all = np.concatenate(fluid_points) if fluid_points else np.zeros((0, dim))
    if data["domain"]["walls"] == "boundary" and len(fluid_all):
        # Boundary walls keep fluid half a spacing inside (the first lattice layer): a mesh
        # filled up to the domain's planes starts there, not kicked there on the first step.
        inset = 0.5 * spacing
        lo = np.asarray(data["domain"]["min"]) + inset
        hi = np.asarray(data["domain"]["max"]) - inset
        fluid_all = np.clip(fluid_all, lo, hi)
    positions = np.concatenate([fluid_all, static_all])
    if len(positions) == 0:
        raise SceneError("the scene's boxes hold no particles")
    labelled = [
        (f"fluid{i}", b["name"], p) for i, (b, p) in enumerate(zip(data["fluid"], fluid_points))
    ]
    labelled += [(g, g, p) for (g, _), p in zip(mesh_fluid, fluid_points[len(data["fluid"]) :])]
    labelled += [
        (f"static{i}", b["name"], p) for i, (b, p) in enumerate(zip(data["static"], static_points))
    ]
    labelled += [(g, g, p) for (g, _), p in zip(mesh_static, static_points[len(data["static"]) :])]
    return Seeded(
        positions=positions,
        static=np.arange(len(positions)) >= len(fluid_all),
        groups=_group_masks(labelled, len(positions)),
        n_fluid=len(fluid_all),
    )


def _outside_bodies(points: np.ndarray, scene_bodies: tuple, spacing: float) -> np.ndarray:
    """The points at least half a spacing outside every body (where the collision response
    keeps fluid: seeded closer, the first step would kick them out)."""
    from jpbf.physics import bodies as bodies_mod

    if not len(points):
        return points
    keep = np.ones(len(points), bool)
    # Compiled once a body: op by op, a mesh's sampling compiled each of its operations.
    distance = jax.jit(bodies_mod.distance, static_argnums=0, static_argnames="gradient")
    for body in scene_bodies:
        d, _ = distance(body, jnp.asarray(points, jnp.float32), gradient=False)
        keep &= np.asarray(d) >= 0.5 * spacing * (1 - 1e-3)
    return points[keep]


def _group_masks(labelled, n: int) -> dict:
    """name -> [n] mask from (default name, given name, points) in particle order; boxes
    sharing a name form one group."""
    groups, start = {}, 0
    for default_name, name, points in labelled:
        name = name or default_name
        mask = groups.get(name, np.zeros(n, bool))
        mask[start : start + len(points)] = True
        groups[name] = mask
        start += len(points)
    return groups


def static_masses(data: dict, seeded: Seeded, lattice) -> np.ndarray:
    """Static particles' masses: like fluid (`lattice`) or Akinci volumes (`akinci`)."""
    points = seeded.positions[seeded.n_fluid :]
    density = data["physics"]["static_rest_density"]
    if data["particles"]["static_mass"] == "akinci" and len(points):
        return density * akinci_volumes(points, data["solver"]["kernel_radius"])
    return np.full(len(points), density / lattice.kernel_sum)


def config_of(data: dict, dtype: str, has_static: bool, bodies: tuple = ()) -> Config:
    """The static configuration: what changes the compiled step."""
    solver, physics = data["solver"], data["physics"]
    return Config(
        dim=data["dim"],
        iterations=solver["iterations"],
        kernel_radius=float(solver["kernel_radius"]),
        spacing=float(data["particles"]["spacing"]),
        domain_min=tuple(data["domain"]["min"]),
        domain_max=tuple(data["domain"]["max"]),
        scorr=physics["scorr_k"] > 0,
        vorticity=physics["vorticity"] > 0,
        xsph=physics["viscosity"] > 0,
        has_static=has_static or bool(data.get("events")),
        events=bool(data.get("events")),
        gravity_keys=bool(data.get("gravity_keys")),
        motion=bool(data.get("motion")),
        unilateral=solver["constraint"] == "unilateral",
        neighbor_backend=solver["neighbor_backend"],
        neighbor_capacity_multiplier=solver["neighbor_capacity_multiplier"],
        pair_backend=solver["pair_backend"],
        dtype=dtype,
        substeps=solver["substeps"],
        max_speed=solver["max_speed"],
        walls=data["domain"]["walls"],
        bodies=tuple(bodies),
        friction=physics["friction"] > 0,
        friction_law=physics["friction_law"],
    )


def params_of(data: dict, dtype: str) -> Params:
    """The differentiable parameters, as arrays of `dtype`."""
    solver, physics = data["solver"], data["physics"]
    values = dict(
        dt=solver["dt"],
        gravity=physics["gravity"],
        rest_density=physics["rest_density"],
        relaxation=solver["relaxation"],
        scorr_k=physics["scorr_k"],
        scorr_n=physics["scorr_n"],
        scorr_dq=physics["scorr_dq"],
        vorticity=physics["vorticity"],
        viscosity=physics["viscosity"],
        friction=physics["friction"],
    )
    return Params(**{k: jnp.asarray(v, dtype=dtype) for k, v in values.items()})


# ----------------------------------------------------------------------------- TOML out


def mesh_groups(entry: dict, i: int):
    """A `[[mesh]]` entry's meshes, loaded and transformed, as [(group, [(object, mesh)])]:
    one group per object named `NAME.OBJECT` with `split`, else one of them all."""
    name = entry["name"] or f"mesh{i}"
    path = resolve_path(entry["file"], None)
    matrix = transform_matrix(entry["scale"], entry["rotation"], entry["translation"])
    meshes = load_meshes(path, matrix, entry["object"])
    if entry["split"]:
        return [(f"{name}.{obj}", [(obj, m)]) for obj, m in meshes]
    return [(name, meshes)]


def mesh_points(data: dict):
    """The `[[mesh]]` entries of a resolved scene as ([(group, static points)],
    [(group, fluid points)]), on the lattice anchored at the domain's lower corner.

    A file with several objects gives one group per object named `NAME.OBJECT` with
    `split = true`, else one group of them all merged (their insides united: a point is
    inside if the merged surface winds around it).
    """

    spacing = data["particles"]["spacing"]
    h = data["solver"]["kernel_radius"]
    origin = np.asarray(data["domain"]["min"], float)
    lo, hi = origin, np.asarray(data["domain"]["max"], float)
    static, fluid = [], []
    for i, entry in enumerate(data.get("mesh", [])):
        if entry["role"] != "fluid" and entry["boundary"] == "implicit":
            continue  # a distance field (`bodies_of`), no particles
        label = f"mesh[{i}] ('{entry['file']}')"
        try:
            parts = mesh_groups(entry, i)
            thickness = entry["thickness"] if entry["thickness"] is not None else h
            for group, members in parts:
                points = mesh_particles(
                    [m for _, m in members],
                    entry["role"],
                    spacing,
                    origin,
                    thickness,
                    entry["clip_min"],
                    entry["clip_max"],
                    label=label,
                )
                inside = np.all((points >= lo) & (points <= hi), axis=1)
                if not inside.all() and entry["role"] == "fluid":
                    raise SceneError(
                        f"{label}: {int((~inside).sum())} fluid particles lie outside the domain"
                    )
                points = points[inside]
                if not len(points):
                    raise SceneError(f"{label} gives no particles inside the domain")
                (fluid if entry["role"] == "fluid" else static).append((group, points))
        except GeometryError as err:
            raise SceneError(
                f"{label}: {err}" if not str(err).startswith(label) else str(err)
            ) from None
    return static, fluid


def attach_events(
    state, params, data: dict, groups: dict, fluid_mass: float, dtype: str, substeps: int = 1
):
    """Give a built State and Params what the scene's events and gravity keys need
    (nothing for a scene without them). Raises SceneError for an unknown group."""
    scene_events = data.get("events") or []
    keys = data.get("gravity_keys") or []
    if not scene_events and not keys and not data.get("motion"):
        return state, params
    dt = data["solver"]["dt"] / max(1, substeps)
    names = list(groups)
    schedule = None
    if scene_events:
        group = np.zeros(state.n_particles, np.int32)
        for index, name in enumerate(names):
            group[np.asarray(groups[name])] = index
        order = sorted(range(len(scene_events)), key=lambda e: scene_events[e]["t"])  # stable
        for e in order:
            if scene_events[e]["group"] not in groups:
                raise SceneError(
                    f"events[{e}].group '{scene_events[e]['group']}' is no group of "
                    f"this scene (groups: {', '.join(names)})"
                )
        schedule = events.Schedule(
            group=jnp.asarray(group),
            base_static=state.static,
            base_mass=state.mass,
            fluid_mass=jnp.asarray(fluid_mass, dtype),
            event_step=jnp.asarray(
                [events.event_step(scene_events[e]["t"], dt) for e in order], jnp.int32
            ),
            event_action=jnp.asarray(
                [events.ACTIONS.index(scene_events[e]["action"]) for e in order], jnp.int32
            ),
            event_group=jnp.asarray(
                [names.index(scene_events[e]["group"]) for e in order], jnp.int32
            ),
        )
    state = dataclasses.replace(state, step=jnp.asarray(0, jnp.int32), schedule=schedule)
    if schedule is not None:
        static, active, mass = events.flags_at(schedule, state.step)
        state = dataclasses.replace(
            state,
            static=static | ~active,
            mass=jnp.where(active, mass, 0.0).astype(state.mass.dtype),
        )
    if keys:
        params = dataclasses.replace(
            params,
            gravity=jnp.asarray(keys[0]["value"], dtype),
            gravity_times=jnp.asarray([k["t"] for k in keys], dtype),
            gravity_values=jnp.asarray([k["value"] for k in keys], dtype),
        )
    return state, params


# A moving wall may travel at most this many spacings per (sub)step. Measured
# (experiments/moving_walls.py, a plate driven through a pool): a one-layer plate lets no
# fluid through up to 0.3 spacings per step and some from 0.5; two layers none up to 0.5
# and 64 of 2 820 particles at 1; the wine bottle's three-layer glass, turning at up to 0.44
# spacings per step, let 9 of 4 212 through, none at 2 substeps.
MAX_WALL_STEP = 0.3
# An implicit body may travel this many: its field is traced along each particle's move in
# its frame, and in the same runs a one-spacing implicit plate let nothing through up to 4
# spacings per step; but the fluid it shoves piles up faster than the iterations hold it
# (mean density error at the runs' end 4.4 % at 0.3 spacings per step, 6.7 % at 1, 10 % at
# 2, 36 % at 3).
MAX_BODY_STEP = 1.0


def _body_points(body) -> np.ndarray:
    """The corners of a body's box, or a mesh's convex hull's vertices: what a rigid motion's
    extremes are checked on."""
    if body.shape == "box":
        lo = np.asarray(body.center) - np.asarray(body.half)
        hi = np.asarray(body.center) + np.asarray(body.half)
    else:
        return np.asarray(body.hull, float)
    corners = np.asarray(list(np.ndindex(*([2] * len(lo)))), float)
    return lo + corners * (hi - lo)


def _centroid(group) -> np.ndarray:
    """The volume-weighted centre of a group of bodies' bounding boxes (a box's is exact)."""
    centres, volumes = [], []
    for body in group:
        corners = _body_points(body)
        lo, hi = corners.min(axis=0), corners.max(axis=0)
        centres.append((lo + hi) / 2)
        volumes.append(float(np.prod(hi - lo)))
    return np.average(np.asarray(centres), axis=0, weights=np.asarray(volumes))


def attach_motion(state, params, data: dict, groups: dict, dtype: str, scene_bodies=()):
    """Give a built State and Params the scene's `[[motion]]` (see `jpbf.physics.motion`), with the
    moving groups placed at their pose at t = 0. Raises SceneError for a group that does not
    exist, is not static, moves twice, leaves the domain or moves too fast for the step. A
    group may name an implicit body (`bodies_of`): its field follows the motion."""
    from jpbf.physics import motion as motion_mod

    entries = data["motion"]
    by_name: dict = {}
    for body in scene_bodies:
        by_name.setdefault(body.name, []).append(body)
    names = list(groups)
    static = np.asarray(state.static)
    origin = np.asarray(state.position, float)
    membership = np.full(len(static), -1, np.int32)
    longest = max(len(e["keys"]) for e in entries)
    times, moves, turns, pivots = [], [], [], []
    for g, entry in enumerate(entries):
        label = f"motion[{g}]"
        name = entry["group"]
        if name in by_name:  # an implicit body: no particles to place
            keys = entry["keys"]
            t = [k["t"] for k in keys] + [np.inf] * (longest - len(keys))
            keys = keys + [keys[-1]] * (longest - len(keys))
            times.append(t)
            moves.append([k["translation"] for k in keys])
            turns.append([k["rotation"] for k in keys])
            pivot = entry["pivot"] if entry["pivot"] is not None else _centroid(by_name[name])
            pivots.append(pivot)
            continue
        if name not in groups:
            raise SceneError(
                f"{label}.group '{name}' is no group of this scene (groups: {', '.join(names)})"
            )
        mask = np.asarray(groups[name], bool)
        if not static[mask].all():
            raise SceneError(f"{label}.group '{name}' is fluid: only static groups can move")
        if (membership[mask] >= 0).any():
            raise SceneError(f"{label}.group '{name}' already has a motion")
        membership[mask] = g
        keys = entry["keys"]
        t = [k["t"] for k in keys]
        # Pad to the longest key list with copies of the last key at t = ∞: the last real key
        # holds to the end (and its gradient with it).
        t += [np.inf] * (longest - len(keys))
        keys = keys + [keys[-1]] * (longest - len(keys))
        times.append(t)
        moves.append([k["translation"] for k in keys])
        turns.append([k["rotation"] for k in keys])
        pivot = entry["pivot"] if entry["pivot"] is not None else origin[mask].mean(axis=0)
        pivots.append(pivot)
    params = dataclasses.replace(
        params,
        motion_times=jnp.asarray(times, dtype),
        motion_translation=jnp.asarray(moves, dtype),
        motion_rotation=jnp.asarray(turns, dtype),
        motion_pivot=jnp.asarray(pivots, dtype),
    )
    state = dataclasses.replace(
        state,
        motion_group=jnp.asarray(membership),
        motion_origin=jnp.asarray(origin, dtype),
    )
    _check_motion(data, params, membership, origin, by_name)
    placed = jax.jit(motion_mod.positions)(params, state, jnp.asarray(0.0, dtype))  # one compile
    moving = jnp.asarray(membership >= 0)[:, None]
    return dataclasses.replace(state, position=jnp.where(moving, placed, state.position)), params


@jax.jit
def _poses_over_time(times, translations, rotations, t):
    """A motion's (rotation, move) at every time of `t`: one compiled call, where the same
    vmap run op by op compiled each of its operations (seconds for a scene with motion)."""
    from jpbf.physics import motion as motion_mod

    return jax.vmap(motion_mod.pose, in_axes=(None, None, None, 0))(
        times, translations, rotations, t
    )


def _check_motion(
    data: dict, params, membership: np.ndarray, origin: np.ndarray, by_name=None
) -> None:
    """Every moving group inside the domain and slower than `MAX_WALL_STEP` spacings per
    (sub)step at every step of the run, `MAX_BODY_STEP` for an implicit body (checked on the
    hull of each group's particles, or its bodies' corners)."""

    solver = data["solver"]
    substeps = max(1, solver["substeps"])
    dt = solver["dt"] / substeps
    steps = data["steps"] * substeps
    spacing = data["particles"]["spacing"]
    lo, hi = np.asarray(data["domain"]["min"]), np.asarray(data["domain"]["max"])
    slack = 1e-6 * float(np.max(hi - lo))
    keys = {
        name: np.asarray(getattr(params, name), float)
        for name in ("motion_times", "motion_translation", "motion_rotation", "motion_pivot")
    }
    t = np.arange(steps + 1) * dt
    for g, entry in enumerate(data["motion"]):
        implicit = bool(by_name) and entry["group"] in by_name
        if implicit:
            points = np.concatenate([_body_points(b) for b in by_name[entry["group"]]])
        else:
            points = _hull_points(origin[membership == g])
        relative = points - keys["motion_pivot"][g]
        rotations, moves = _poses_over_time(
            jnp.asarray(keys["motion_times"][g]),
            jnp.asarray(keys["motion_translation"][g]),
            jnp.asarray(keys["motion_rotation"][g]),
            jnp.asarray(t),
        )
        path = (
            keys["motion_pivot"][g]
            + np.asarray(moves)[:, None]
            + np.einsum("tij,nj->tni", np.asarray(rotations), relative)
        )  # [steps + 1, hull, dim]
        if not np.isfinite(path).all():
            k = int(np.argmax(~np.isfinite(path).all(axis=(1, 2))))
            raise SceneError(
                f"motion[{g}] gives group '{entry['group']}' a non-finite position at "
                f"t = {t[k]:.4g} s"
            )
        outside = (path < lo - slack) | (path > hi + slack)
        if outside.any():
            k, _, axis = np.argwhere(outside)[0]
            raise SceneError(
                f"motion[{g}] takes group '{entry['group']}' outside the domain at "
                f"t = {t[k]:.4g} s (axis {'xyz'[axis]}): enlarge the domain or change the keys"
            )
        travel = np.linalg.norm(np.diff(path, axis=0), axis=-1).max(axis=1) / spacing
        limit = MAX_BODY_STEP if implicit else MAX_WALL_STEP
        if len(travel) and travel.max() > limit * (1.0 + 1e-3):  # (the poses are float32)
            k = int(np.argmax(travel))
            needed = int(np.ceil(substeps * travel[k] / limit))
            why = (
                "or the fluid it shoves piles up faster than the iterations hold it"
                if implicit
                else "or fluid tunnels through it"
            )
            raise SceneError(
                f"motion[{g}] moves group '{entry['group']}' {travel[k]:.2f} spacings in one "
                f"step at t = {t[k]:.4g} s (at most {limit:g}, {why}): set solver.substeps "
                f"to {needed} or slow the motion"
            )


def _hull_points(points: np.ndarray) -> np.ndarray:
    """The vertices of the points' convex hull (all the points where it is degenerate): a
    rigid motion's extremes and fastest points are among them."""
    from scipy.spatial import ConvexHull, QhullError

    if len(points) <= points.shape[1] + 1:
        return points
    try:
        return points[ConvexHull(points).vertices]
    except QhullError:
        return points
