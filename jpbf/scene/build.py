"""Building a validated scene into arrays: the lattice, meshes, masses, groups, events and
gravity keys, and the static `Config` apart from the differentiable `Params`."""

from __future__ import annotations

import dataclasses

import jax.numpy as jnp
import numpy as np

from jpbf import events, kernels
from jpbf.errors import GeometryError, SceneError
from jpbf.scene.meshes import load_meshes, mesh_particles, resolve_path, transform_matrix
from jpbf.scene.schema import Scene, check_resolution
from jpbf.state import (
    Config,
    Params,
    State,
    lattice_constants,
)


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
    seeded = seed(data)
    fluid_mass = data["physics"]["rest_density"] / lattice.kernel_sum
    mass = np.concatenate(
        [np.full(seeded.n_fluid, fluid_mass), static_masses(data, seeded, lattice)]
    )
    config = config_of(data, dtype, has_static=bool(seeded.static.any()))
    params = params_of(data, dtype)
    state = State(
        position=jnp.asarray(seeded.positions, dtype),
        velocity=jnp.zeros(seeded.positions.shape, dtype),
        mass=jnp.asarray(mass, dtype),
        static=jnp.asarray(seeded.static),
    )
    if data.get("events") or data.get("gravity_keys"):
        state, params = attach_events(
            state, params, data, seeded.groups, fluid_mass, dtype, config.substeps
        )
    return Built(state=state, params=params, config=config, groups=seeded.groups)


@dataclasses.dataclass(frozen=True)
class Seeded:
    """The scene's particles on the lattice: fluid first, then static, with group masks."""

    positions: np.ndarray  # [N, dim]
    static: np.ndarray  # [N] bool
    groups: dict  # name -> [N] bool
    n_fluid: int


def seed(data: dict) -> Seeded:
    """Lattice points of every box and mesh; fluid overlapped by static particles dropped,
    and kept half a spacing inside boundary walls."""
    dim, spacing = data["dim"], data["particles"]["spacing"]
    static_points = [lattice_box(b["min"], b["max"], spacing) for b in data["static"]]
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


def config_of(data: dict, dtype: str, has_static: bool) -> Config:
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
        unilateral=solver["constraint"] == "unilateral",
        neighbor_backend=solver["neighbor_backend"],
        neighbor_capacity_multiplier=solver["neighbor_capacity_multiplier"],
        pair_backend=solver["pair_backend"],
        dtype=dtype,
        substeps=solver["substeps"],
        max_speed=solver["max_speed"],
        walls=data["domain"]["walls"],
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
    )
    return Params(**{k: jnp.asarray(v, dtype=dtype) for k, v in values.items()})


# ----------------------------------------------------------------------------- TOML out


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
        label = f"mesh[{i}] ('{entry['file']}')"
        name = entry["name"] or f"mesh{i}"
        try:
            path = resolve_path(entry["file"], None)
            matrix = transform_matrix(entry["scale"], entry["rotation"], entry["translation"])
            meshes = load_meshes(path, matrix, entry["object"])
            parts = (
                [(f"{name}.{obj}", [(obj, m)]) for obj, m in meshes]
                if entry["split"]
                else [(name, meshes)]
            )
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
    if not scene_events and not keys:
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
