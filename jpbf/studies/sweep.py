"""Batched sweeps: many members of one scene (a grid of scene keys) run as few compiled batches.

Members that share a `Config`, a step count and a particle count form a group, run as one
`vmap` over their `Params` and initial `State`: new parameter values (dt, ε, XSPH c, …) cost
no compilation, while keys that change the `Config` (iterations, kernel radius, precision)
give one compilation per group. Members whose particle counts differ are padded to the
group's largest count with inert entries (static, zero mass, spread on a coarse lattice):
they never move and add nothing to any density, λ or correction.

With several devices the batch axis is sharded across them (`jax.sharding`); the batch is
padded to a multiple of the device count with copies that are dropped from the results.

A member that fails does not stop the others: a NaN marks it `non_finite` (with the step), a
neighbour list that still overflows after repeated growth marks it `overflow`; its last good
state is carried on unchanged so it cannot disturb the batch.
"""

from __future__ import annotations

import csv
import dataclasses
import itertools
import math
import os
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from jpbf import scene as scene_mod
from jpbf.inverse.observe import front_edge
from jpbf.physics import neighbors as nbr
from jpbf.physics.state import State
from jpbf.scene import SceneError
from jpbf.simulate.rollout import simulator_for, stack

MAX_REALLOCATIONS = 6
COLUMNS = (
    "member",
    "group",
    "status",
    "failed_step",
    "particles",
    "steps",
    "simulated_seconds",
    "wall_seconds_per_simulated_second",
    "cpu_seconds_per_simulated_second",
    "compile_seconds",
    "density_error_mean",
    "density_error_max",
    "reference_distance",
    "front_error",
)


def parse_grid(items: list[str]) -> list[tuple[str, list]]:
    """`KEY=V1,V2,...` strings → [(key, [values])]. Values are parsed as scene values."""
    grid = []
    for item in items:
        key, sep, text = item.partition("=")
        key = key.strip()
        if not sep or not key or not text.strip():
            raise SceneError(f"--grid expects KEY=V1,V2,..., got '{item}'")
        values = [scene_mod.parse_value(v.strip()) for v in _split_values(text)]
        grid.append((key, values))
    if len({k for k, _ in grid}) != len(grid):
        raise SceneError("each --grid key may be given once")
    return grid


def _split_values(text: str) -> list[str]:
    """Split on commas outside brackets, so vectors like [0,-9.81] stay whole."""
    parts, depth, current = [], 0, ""
    for ch in text:
        depth += ch == "["
        depth -= ch == "]"
        if ch == "," and depth == 0:
            parts.append(current)
            current = ""
        else:
            current += ch
    return parts + [current]


def members(grid: list[tuple[str, list]]) -> list[dict]:
    """The Cartesian product of the grid, one dict of scene overrides per member."""
    keys = [k for k, _ in grid]
    return [dict(zip(keys, combo)) for combo in itertools.product(*(v for _, v in grid))]


@dataclasses.dataclass
class MemberResult:
    member: int
    values: dict
    group: int
    status: str = "ok"  # ok | non_finite | overflow
    failed_step: int = -1
    particles: int = 0
    steps: int = 0
    simulated_seconds: float = 0.0
    wall_seconds_per_simulated_second: float = float("nan")
    cpu_seconds_per_simulated_second: float = float(
        "nan"
    )  # process CPU time: robust to a busy machine
    compile_seconds: float = float("nan")
    density_error_mean: float = float("nan")
    density_error_max: float = float("nan")
    reference_distance: float = float("nan")
    front_error: float = float("nan")
    final_state: State | None = dataclasses.field(default=None, repr=False)
    front: np.ndarray | None = dataclasses.field(default=None, repr=False)  # [frames, 2]: t, x


# ----------------------------------------------------------------------------- padding


def pad_state(state: State, n: int, config) -> State:
    """`state` with inert entries appended up to `n` particles: static, mass 0, on a lattice of
    spacing just over h across the domain (top first), so no cell or row gets crowded."""
    extra = n - state.n_particles
    if extra <= 0:
        return state
    if getattr(state, "schedule", None) is not None:
        # An event schedule holds per-particle group data that padding would have to extend.
        raise SceneError(
            "members of a scene with [[events]] must have equal particle counts to be "
            "swept together (padding scenes with events is not supported)"
        )
    lo, hi = np.asarray(config.domain_min, float), np.asarray(config.domain_max, float)
    step = config.kernel_radius * 1.01
    axes = [
        lo[d] + step / 2 + step * np.arange(max(1, int((hi[d] - lo[d]) // step)))
        for d in range(config.dim)
    ]
    lattice = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, config.dim)
    lattice = lattice[
        np.argsort(-lattice[:, -1] if config.dim == 3 else -lattice[:, 1], kind="stable")
    ]
    if len(lattice) < extra:
        raise SceneError(f"cannot pad {extra} entries into the domain (room for {len(lattice)})")
    dtype = state.position.dtype
    pos = jnp.concatenate([state.position, jnp.asarray(lattice[:extra], dtype)])
    fields = {
        "position": pos,
        "velocity": jnp.concatenate([state.velocity, jnp.zeros((extra, config.dim), dtype)]),
        "mass": jnp.concatenate([state.mass, jnp.zeros(extra, dtype)]),
        "static": jnp.concatenate([state.static, jnp.ones(extra, bool)]),
    }
    if state.motion_group is not None:  # padding belongs to no moving group
        fields["motion_group"] = jnp.concatenate(
            [state.motion_group, jnp.full(extra, -1, state.motion_group.dtype)]
        )
        fields["motion_origin"] = jnp.concatenate(
            [state.motion_origin, fields["position"][-extra:]]
        )
    # Any further per-particle fields (added by later features) are padded with their first
    # static-like value: zeros.
    for f in dataclasses.fields(state):
        if f.name not in fields:
            value = getattr(state, f.name)
            if hasattr(value, "shape") and value.ndim >= 1 and value.shape[0] == state.n_particles:
                fields[f.name] = jnp.concatenate(
                    [value, jnp.zeros((extra, *value.shape[1:]), value.dtype)]
                )
    return dataclasses.replace(state, **fields)


# ----------------------------------------------------------------------------- one group


def _member(tree, i):
    return jax.tree_util.tree_map(lambda x: x[i], tree)


def _shard(tree, devices):
    """Place the leading (batch) axis of every leaf across `devices`."""
    if len(devices) < 2:
        return tree
    from jax.sharding import Mesh, NamedSharding, PartitionSpec

    mesh = Mesh(np.asarray(devices), ("batch",))
    spec = lambda x: NamedSharding(mesh, PartitionSpec("batch", *([None] * (x.ndim - 1))))  # noqa: E731
    return jax.tree_util.tree_map(lambda x: jax.device_put(x, spec(x)), tree)


def _host(tree):
    """Every leaf as NumPy on this host. A leaf sharded over several processes
    (`jax.distributed`) is gathered from all of them (a collective: every process calls it)."""

    def one(x):
        if isinstance(x, jax.Array) and not x.is_fully_addressable:
            from jax.experimental import multihost_utils

            return np.asarray(multihost_utils.process_allgather(x, tiled=True))
        return np.asarray(x)

    return jax.tree_util.tree_map(one, tree)


def run_group(
    config, params_list, states, steps: int, save_every: int, devices=None, progress=None
):
    """Run one group of members in a vmapped batch. Returns per-member dicts of results."""
    devices = list(devices or jax.devices())
    members_n = len(params_list)
    size = int(math.ceil(members_n / len(devices)) * len(devices))
    order = list(range(members_n)) + [members_n - 1] * (size - members_n)  # pad with copies
    params = _shard(stack([params_list[i] for i in order]), devices)
    stacked = stack([states[i] for i in order])
    fluid = ~np.asarray(stacked.static)  # [B, N], read before sharding (host-local)
    state = _shard(stacked, devices)
    sim = simulator_for(config)
    neighbors = _shard(sim.allocate_batch([states[i] for i in order]), devices)

    chunk_fns, compiled = {}, set()
    timing = {"compile": 0.0, "wall": 0.0, "cpu": 0.0}

    def run_chunk(length, params, state, neighbors, first):
        """One batched chunk. A new shape (chunk length, capacities after a repair) is compiled
        first and apart, so the run's wall and CPU time hold execution only."""
        if length not in chunk_fns:
            f = lambda p, s, n, k: sim.chunk(p, s, n, k, length)  # noqa: E731
            chunk_fns[length] = jax.jit(jax.vmap(f, in_axes=(0, 0, 0, None)))
        args = (params, state, neighbors, jnp.asarray(first, jnp.int32))
        signature = (length, tuple(x.shape for x in jax.tree_util.tree_leaves(neighbors)))
        if signature not in compiled:
            t0 = time.perf_counter()
            chunk_fns[length].lower(*args).compile()
            timing["compile"] += time.perf_counter() - t0
            compiled.add(signature)
        t0, c0 = time.perf_counter(), time.process_time()
        out = jax.block_until_ready(chunk_fns[length](*args))
        timing["wall"] += time.perf_counter() - t0
        timing["cpu"] += time.process_time() - c0
        return out

    alive = np.ones(size, bool)
    failed_step = np.full(size, -1)
    status = np.array(["ok"] * size, dtype=object)
    err_sum, err_max, frames = np.zeros(size), np.zeros(size), 0
    fronts = [[] for _ in range(size)]
    step = 0
    while step < steps:
        length = min(save_every, steps - step)
        for attempt in range(MAX_REALLOCATIONS + 1):
            new_state, new_nbrs, _, checks, bad = run_chunk(length, params, state, neighbors, step)
            mean, worst = checks.density_error_mean, checks.density_error_max
            over = _host(nbr.overflowed(new_nbrs)).reshape(size) & alive
            if not over.any() or attempt == MAX_REALLOCATIONS:
                break
            # Repair: grow every list to what the overflowing members need, re-run the chunk.
            here, failed, lists = _host(state), _host(new_nbrs), _host(neighbors)
            grown = [
                sim.search.grow(
                    _member(lists, i), _member(here, i).position, failed=_member(failed, i)
                )
                for i in np.flatnonzero(over)
            ]
            slots = max(nbr.capacity(g) for g in grown)
            cells = max(nbr.cell_capacity(g) for g in grown)
            neighbors = _shard(
                sim.allocate_batch([_member(here, i) for i in range(size)], slots, cells), devices
            )
        bad = _host(bad)
        newly_nan = alive & ~over & (bad >= 0)
        failed_step[newly_nan] = bad[newly_nan]
        status[newly_nan] = "non_finite"
        failed_step[over] = step
        status[over] = "overflow"
        alive &= ~(newly_nan | over)
        # Failed members keep their last good state, so they cannot disturb the batch.
        keep = jnp.asarray(alive)
        choose = lambda new, old: jnp.where(keep.reshape((-1,) + (1,) * (new.ndim - 1)), new, old)  # noqa: E731
        state = jax.tree_util.tree_map(choose, new_state, state)
        neighbors = (
            jax.tree_util.tree_map(choose, new_nbrs, neighbors) if alive.any() else neighbors
        )
        mean, worst = _host(mean), _host(worst)
        err_sum += np.where(alive, mean, 0.0)
        err_max = np.maximum(err_max, np.where(alive, worst, 0.0))
        frames += 1
        step += length
        x = _host(state.position)[..., 0]
        for i in range(size):
            fronts[i].append((step, front_edge(x[i][fluid[i]], config.spacing)))
        if progress is not None:
            progress(step, steps)
    results, final = [], _host(state)
    for i in range(members_n):
        results.append(
            dict(
                status=str(status[i]),
                failed_step=int(failed_step[i]),
                steps=steps,
                compile_seconds=timing["compile"],
                wall_seconds=timing["wall"]
                / members_n,  # the batch's time shared among its members
                cpu_seconds=timing["cpu"] / members_n,
                density_error_mean=err_sum[i] / max(frames, 1)
                if status[i] == "ok"
                else float("nan"),
                density_error_max=err_max[i] if status[i] == "ok" else float("nan"),
                final_state=_member(final, i),
                front=np.asarray(fronts[i], float),
            )
        )
    return results


# ----------------------------------------------------------------------------- accuracy


def load_front_data(name: str = "martin_moyce_a1125.csv") -> np.ndarray:
    """The experimental surge front [(T, Z)] shipped with jpbf (T = t·sqrt(2g/a), Z = z/a)."""
    from importlib import resources

    text = resources.files("jpbf").joinpath("data", name).read_text()
    rows = [
        line.split(",")
        for line in text.splitlines()
        if line.strip() and not line.startswith("#") and not line.startswith("T")
    ]
    return np.asarray(rows, float)


def column_width(scene: scene_mod.Scene) -> float | None:
    """a, if the scene is a dam break after Martin & Moyce: one fluid column 2a high at x = 0."""
    boxes = scene.data.get("fluid") or []
    if len(boxes) != 1 or scene.data.get("static"):
        return None
    lo, hi = np.asarray(boxes[0]["min"], float), np.asarray(boxes[0]["max"], float)
    a, height = hi[0] - lo[0], hi[1] - lo[1]
    domain_lo = np.asarray(scene.data["domain"]["min"], float)
    if abs(lo[0] - domain_lo[0]) > 1e-9 or abs(height - 2 * a) > 0.05 * a:
        return None
    return float(a)


def front_error(
    front: np.ndarray,
    dt: float,
    a: float,
    g: float,
    x0: float,
    data: np.ndarray,
    x_end: float = np.inf,
) -> float:
    """RMS of Z(simulated) − Z(experiment), Z = (x − x0)/a, over the experiment's points that
    lie in the simulated time range before the front reaches `x_end` (the far wall).

    `front` rows are (step, front x) after each saved chunk, the front being the fluid's edge
    (`observe.front_edge`); the initial front (x0 + a at T = 0) is prepended."""
    front = np.vstack([[0.0, x0 + a], front])
    T = front[:, 0] * dt * math.sqrt(2 * g / a)
    Z = (front[:, 1] - x0) / a
    free = front[:, 1] < x_end
    if free.sum() < 2:
        return float("nan")
    last = int(np.argmin(free)) if not free.all() else len(free)
    T, Z = T[:last], Z[:last]
    inside = (data[:, 0] >= T.min()) & (data[:, 0] <= T.max())
    if inside.sum() < 2:
        return float("nan")
    simulated = np.interp(data[inside, 0], T, Z)
    return float(np.sqrt(np.mean((simulated - data[inside, 1]) ** 2)))


def occupancy_distance(a_state, b_state, config) -> float:
    """Relative L1 distance (0 to 2) of the fluid occupancy fields of two states, each particle
    splatted as a Gaussian of width h on cells of h (`jpbf.inverse.observe.cell_occupancy`): a
    correspondence-free distance, valid across resolutions and time steps. The splat keeps
    the lattice's discreteness (a particle moving to the next cell) from dominating it."""
    from jpbf.inverse.observe import cell_occupancy

    lo, hi = np.asarray(config.domain_min, float), np.asarray(config.domain_max, float)
    cells = tuple(
        max(1, int(round((hi[d] - lo[d]) / config.kernel_radius))) for d in range(config.dim)
    )

    def field(state):
        grid = np.asarray(
            cell_occupancy(
                jnp.asarray(
                    state.position, jnp.float64 if jax.config.jax_enable_x64 else jnp.float32
                ),
                jnp.asarray(state.static),
                lo,
                hi,
                cells,
                config.kernel_radius,
            )
        )
        return grid / max(grid.sum(), 1e-30)

    return float(np.abs(field(a_state) - field(b_state)).sum())


# ----------------------------------------------------------------------------- the sweep


def sweep(
    scene_source: str,
    grid: list[tuple[str, list]],
    overrides: dict | None = None,
    precision: str = "float32",
    reference: dict | None = None,
    devices=None,
    progress=None,
) -> list[MemberResult]:
    """Run every member of `grid` over the scene. `reference` (scene overrides, e.g.
    {"solver.iterations": 40}) adds a converged run and the distance of each member's final
    fluid occupancy to it; the reference takes the member's physical grid keys, never its
    numerical ones (`physical_keys`)."""
    overrides = dict(overrides or {})
    plans = []
    for index, values in enumerate(members(grid)):
        scene = scene_mod.load(scene_source, {**overrides, **values})
        built = scene_mod.build(scene, dtype=precision)
        plans.append((index, values, scene, built))
    groups: dict = {}
    for plan in plans:
        _, _, scene, built = plan
        key = (built.config, scene.steps, scene.save_every)
        groups.setdefault(key, []).append(plan)
    data = load_front_data()
    results: list[MemberResult] = []
    references: dict = {}
    for g, ((config, steps, save_every), group) in enumerate(groups.items()):
        n = max(p[3].state.n_particles for p in group)
        if any(p[3].state.n_particles != n for p in group):
            config = dataclasses.replace(config, has_static=True)  # the pads are static
        states = [pad_state(p[3].state, n, config) for p in group]
        outs = run_group(
            config,
            [p[3].params for p in group],
            states,
            steps,
            save_every,
            devices,
            progress=None
            if progress is None
            else (lambda s, total, g=g: progress(g, len(groups), s, total)),
        )
        for (index, values, scene, built), out in zip(group, outs):
            dt = float(built.params.dt)
            r = MemberResult(
                member=index,
                values=values,
                group=g,
                status=out["status"],
                failed_step=out["failed_step"],
                particles=built.state.n_particles,
                steps=steps,
                simulated_seconds=steps * dt,
                wall_seconds_per_simulated_second=out["wall_seconds"] / (steps * dt),
                cpu_seconds_per_simulated_second=out["cpu_seconds"] / (steps * dt),
                compile_seconds=out["compile_seconds"],
                density_error_mean=out["density_error_mean"],
                density_error_max=out["density_error_max"],
                final_state=out["final_state"],
                front=out["front"],
            )
            a = column_width(scene)
            if a is not None and r.status == "ok":
                g_mag = float(np.linalg.norm(np.asarray(built.params.gravity)))
                x0 = float(scene.data["fluid"][0]["min"][0])
                x_end = float(scene.data["domain"]["max"][0]) - built.config.kernel_radius
                r.front_error = front_error(r.front, dt, a, g_mag, x0, data, x_end)
            if reference is not None and r.status == "ok":
                inherited = physical_keys(values, reference)
                ref_key = (scene_source, tuple(sorted((k, str(v)) for k, v in inherited.items())))
                if ref_key not in references:
                    references[ref_key] = _reference_run(
                        scene_source, {**overrides, **inherited}, reference, precision
                    )
                ref_state, ref_config, ref_time = references[ref_key]
                if abs(ref_time - r.simulated_seconds) <= 0.5 * dt + 1e-12:
                    r.reference_distance = occupancy_distance(r.final_state, ref_state, ref_config)
            results.append(r)
    return sorted(results, key=lambda r: r.member)


def is_numerical(key: str) -> bool:
    """Keys that choose how the problem is solved, not which problem: the solver's. The
    spacing is inherited, so that a member is compared with a converged run at its own
    resolution."""
    return key.startswith("solver.")


def physical_keys(values: dict, reference: dict) -> dict:
    """What a member's reference run inherits of its grid values: the physical keys (viscosity,
    gravity, a fluid box) and the spacing, not the solver's keys, which the reference sets
    itself or leaves at the scene's values, nor those the reference sets."""
    return {k: v for k, v in values.items() if not is_numerical(k) and k not in reference}


def _reference_run(scene_source, overrides, reference, precision):
    scene = scene_mod.load(scene_source, {**overrides, **reference})
    built = scene_mod.build(scene, dtype=precision)
    sim = simulator_for(built.config)
    state = built.state
    for frame in sim.frames(built.params, state, scene.steps, scene.steps):
        state = frame.state
    return state, built.config, scene.steps * float(built.params.dt)


# ----------------------------------------------------------------------------- output


def _row(r: MemberResult, keys) -> dict:
    row = {"member": r.member, **{k: _plain(r.values[k]) for k in keys}}
    for c in COLUMNS[1:]:
        row[c] = getattr(r, c)
    return row


def _plain(v):
    return " ".join(str(x) for x in v) if isinstance(v, (list, tuple)) else v


def write_results(
    results: list[MemberResult], grid, out_dir, force: bool = False
) -> tuple[Path, Path]:
    """`sweep.csv` and `sweep.h5` in `out_dir`, each written to a temporary file and renamed."""
    import h5py

    out_dir = Path(out_dir)
    csv_path, h5_path = out_dir / "sweep.csv", out_dir / "sweep.h5"
    for path in (csv_path, h5_path):
        if path.exists() and not force:
            raise FileExistsError(f"'{path}' exists; pass --force to overwrite it")
    out_dir.mkdir(parents=True, exist_ok=True)
    keys = [k for k, _ in grid]
    rows = [_row(r, keys) for r in results]
    header = ["member", *keys, *COLUMNS[1:]]
    tmp = csv_path.with_name(csv_path.name + ".tmp")
    with open(tmp, "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=header)
        writer.writeheader()
        writer.writerows(rows)
    os.replace(tmp, csv_path)
    tmp = h5_path.with_name(h5_path.name + ".tmp")
    with h5py.File(tmp, "w") as f:
        f.attrs["format"] = "jpbf-sweep"
        f.attrs["format_version"] = 1
        f.attrs["keys"] = keys
        for name in header:
            column = [row[name] for row in rows]
            if all(
                isinstance(v, (int, float, np.integer, np.floating)) and not isinstance(v, bool)
                for v in column
            ):
                f.create_dataset(
                    name,
                    data=np.asarray(
                        column, float if any(isinstance(v, float) for v in column) else int
                    ),
                )
            else:
                f.create_dataset(
                    name, data=np.asarray([str(v) for v in column], dtype=h5py.string_dtype())
                )
        fronts = f.create_group("front")
        for r in results:
            if r.front is not None:
                fronts.create_dataset(str(r.member), data=r.front)
    os.replace(tmp, h5_path)
    return csv_path, h5_path
