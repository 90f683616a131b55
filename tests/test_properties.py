"""Property tests (hypothesis): the scene builder on random valid and invalid scenes, and one
solver step on random states. The step is compiled once: every example has the same particle
count, dtype and neighbour capacity (all N − 1 slots, so no list can overflow)."""

import functools
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import jpbf
from jpbf.physics import neighbors as nbr
from jpbf.physics import solver
from jpbf.physics.state import Config, State, default_params

SETTINGS = dict(deadline=None, suppress_health_check=[HealthCheck.too_slow])
finite = dict(allow_nan=False, allow_infinity=False)

# ------------------------------------------------------------------ random valid scenes


@st.composite
def boxes(draw, lo, hi, spacing, prefix):
    """Boxes inside [lo, hi], each at least one spacing (and a margin) wide on every axis."""
    out = []
    for k in range(draw(st.integers(0, 3))):
        corner, size = [], []
        for a, b in zip(lo, hi):
            width = draw(st.floats(1.01 * spacing, b - a, **finite))
            start = a + draw(st.floats(0.0, 1.0)) * max(b - a - width, 0.0)
            corner.append(start)
            size.append(width)
        name = draw(st.sampled_from(["", f"{prefix}a", f"{prefix}b"]))  # equal names merge
        boundary = {"boundary": "particles"} if prefix == "s" else {}  # the lattice's seeding
        out.append(
            {
                **boundary,
                "min": corner,
                "max": [min(c + w, b) for c, w, b in zip(corner, size, hi)],
                "name": name,
            }
        )
    return out


@st.composite
def valid_scenes(draw):
    dim = draw(st.sampled_from([2, 3]))
    spacing = draw(st.floats(0.01, 0.05, **finite))
    lo = [draw(st.floats(-1.0, 1.0, **finite)) for _ in range(dim)]
    hi = [
        a + draw(st.floats(2.5 * spacing, (12 if dim == 2 else 7) * spacing, **finite)) for a in lo
    ]
    fluid, static = draw(boxes(lo, hi, spacing, "f")), draw(boxes(lo, hi, spacing, "s"))
    if not fluid and not static:
        fluid = [{"min": lo, "max": hi}]
    return {
        "dim": dim,
        "steps": draw(st.integers(1, 1000)),
        "domain": {"min": lo, "max": hi},
        "particles": {"spacing": spacing},
        "fluid": fluid,
        "static": static,
    }


def lattice(box, spacing):
    """Lattice centres min + spacing/2 + i·spacing, written independently of jpbf.scene."""
    counts = [int(math.floor((b - a) / spacing + 1e-6)) for a, b in zip(box["min"], box["max"])]
    axes = [a + spacing * (0.5 + np.arange(n)) for a, n in zip(box["min"], counts)]
    return np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, len(counts))


@settings(max_examples=40, **SETTINGS)
@given(valid_scenes())
def test_built_scene_has_its_particles_inside_and_counted(raw):
    built = jpbf.build(jpbf.validate(raw), dtype="float64")
    x = np.asarray(built.state.position)
    static = np.asarray(built.state.static)
    lo, hi = np.asarray(raw["domain"]["min"]), np.asarray(raw["domain"]["max"])
    assert np.all(x >= lo) and np.all(x <= hi)
    s = raw["particles"]["spacing"]
    walls = [lattice(b, s) for b in raw["static"]]
    walls = np.concatenate(walls) if walls else np.zeros((0, raw["dim"]))
    water = (
        np.concatenate([lattice(b, s) for b in raw["fluid"]])
        if raw["fluid"]
        else np.zeros((0, raw["dim"]))
    )
    if len(walls) and len(water):  # static particles win where boxes overlap (brute force)
        water = water[
            np.min(np.linalg.norm(water[:, None] - walls[None], axis=-1), axis=1) > 0.5 * s
        ]
    assert int(static.sum()) == len(walls) and int((~static).sum()) == len(water)
    assert built.config.has_static == bool(len(walls))
    # Groups: static groups cover exactly the static particles, fluid groups the fluid ones.
    static_groups = [m for name, m in built.groups.items() if name.startswith("s")]
    fluid_groups = [m for name, m in built.groups.items() if name.startswith("f")]
    assert np.array_equal(
        np.any(static_groups, axis=0) if static_groups else np.zeros_like(static), static
    )
    assert np.array_equal(
        np.any(fluid_groups, axis=0) if fluid_groups else np.zeros_like(static), ~static
    )
    mass = np.asarray(built.state.mass)
    assert np.all(np.isfinite(mass)) and np.all(mass > 0)
    assert np.all(mass[~static] == mass[~static][0]) if (~static).any() else True


# ------------------------------------------------------------------ random invalid scenes


def _set(tree, path, value):
    node = tree
    for part in path[:-1]:
        node = node[part]
    node[path[-1]] = value


def _drop(tree, path):
    node = tree
    for part in path[:-1]:
        node = node[part]
    del node[path[-1]]


# Each breaks a valid scene in one way the validator must name.
MUTATIONS = {
    "drop dim": lambda r, v: _drop(r, ["dim"]),
    "drop domain.min": lambda r, v: _drop(r, ["domain", "min"]),
    "drop spacing": lambda r, v: _drop(r, ["particles", "spacing"]),
    "drop fluid min": lambda r, v: _drop(r, ["fluid", 0, "min"]),
    "unknown top key": lambda r, v: _set(r, ["x" + v], 1),
    "unknown solver key": lambda r, v: _set(r, ["solver"], {"x" + v: 1}),
    "unknown box key": lambda r, v: _set(r, ["fluid", 0, "x" + v], 1),
    "dim 4": lambda r, v: _set(r, ["dim"], 4),
    "dim string": lambda r, v: _set(r, ["dim"], v),
    "steps float": lambda r, v: _set(r, ["steps"], 1.5),
    "steps and duration": lambda r, v: _set(r, ["duration"], 1.0),
    "no steps": lambda r, v: _drop(r, ["steps"]),
    "steps zero": lambda r, v: _set(r, ["steps"], 0),
    "spacing negative": lambda r, v: _set(r, ["particles", "spacing"], -0.01),
    "spacing string": lambda r, v: _set(r, ["particles", "spacing"], v),
    "spacing nan": lambda r, v: _set(r, ["particles", "spacing"], float("nan")),
    "dt inf": lambda r, v: _set(r, ["solver"], {"dt": float("inf")}),
    "dt bool": lambda r, v: _set(r, ["solver"], {"dt": True}),
    "iterations list": lambda r, v: _set(r, ["solver"], {"iterations": [4]}),
    "constraint choice": lambda r, v: _set(r, ["solver"], {"constraint": v}),
    "substeps zero": lambda r, v: _set(r, ["solver"], {"substeps": 0}),
    "max_speed negative": lambda r, v: _set(r, ["solver"], {"max_speed": -1.0}),
    "kernel radius below spacing": lambda r, v: _set(r, ["solver"], {"kernel_radius": 0.001}),
    "vector too short": lambda r, v: _set(r, ["domain", "min"], [0.0]),
    "vector of strings": lambda r, v: _set(r, ["domain", "max"], [v, v]),
    "vector as table": lambda r, v: _set(r, ["domain", "max"], {"x": 1.0}),
    "gravity wrong length": lambda r, v: _set(r, ["physics"], {"gravity": [0.0] * 5}),
    "domain inverted": lambda r, v: _set(
        r, ["domain", "max"], [a - 1.0 for a in r["domain"]["min"]]
    ),
    "box outside": lambda r, v: _set(
        r, ["fluid", 0, "max"], [a + 10.0 for a in r["domain"]["max"]]
    ),
    "box inverted": lambda r, v: _set(r, ["fluid", 0, "min"], list(r["fluid"][0]["max"])),
    "box too thin": lambda r, v: _set(
        r, ["fluid", 0, "max"], [a + 1e-4 for a in r["fluid"][0]["min"]]
    ),
    "table as scalar": lambda r, v: _set(r, ["physics"], 3),
    "fluid as table": lambda r, v: _set(r, ["fluid"], {"min": [0, 0]}),
    "fluid entry scalar": lambda r, v: _set(r, ["fluid"], [1]),
    "no boxes": lambda r, v: (_set(r, ["fluid"], []), _set(r, ["static"], [])),
    "too many particles": lambda r, v: _set(r, ["particles"], {"spacing": 1e-5}),
    "float32 too far out": lambda r, v: (
        _set(
            r,
            ["domain"],
            {
                "min": [1e5 + a for a in r["domain"]["min"]],
                "max": [1e5 + a for a in r["domain"]["max"]],
            },
        ),
        _set(
            r,
            ["fluid"],
            [
                {
                    "min": [1e5 + a for a in r["domain"]["min"]],
                    "max": [1e5 + a for a in r["domain"]["max"]],
                }
            ],
        ),
    ),
}


def _build(raw):
    return jpbf.build(jpbf.validate(raw), dtype="float32")


@settings(max_examples=60, **SETTINGS)
@given(
    valid_scenes(), st.sampled_from(sorted(MUTATIONS)), st.text("abcdefgh_", min_size=1, max_size=6)
)
def test_invalid_scene_is_one_scene_error_line(raw, mutation, word):
    if (
        mutation.startswith(("drop fluid", "unknown box", "box ", "fluid entry"))
        and not raw["fluid"]
    ):
        raw["fluid"] = [{"min": raw["domain"]["min"], "max": raw["domain"]["max"]}]
    MUTATIONS[mutation](raw, word)
    with pytest.raises(jpbf.SceneError) as info:
        _build(raw)
    message = str(info.value)
    assert message and "\n" not in message


toml_values = st.recursive(
    st.none() | st.booleans() | st.integers(-(10**20), 10**20) | st.floats() | st.text(max_size=5),
    lambda inner: (
        st.lists(inner, max_size=4)
        | st.dictionaries(st.text("abcmnxyz", max_size=4), inner, max_size=3)
    ),
    max_leaves=8,
)


@settings(max_examples=60, **SETTINGS)
@given(valid_scenes(), st.data())
def test_any_value_anywhere_is_accepted_or_a_scene_error(raw, data):
    # Replace one entry, anywhere in the tree, by any TOML-like value: the builder either
    # accepts the scene or answers SceneError with one line; no other exception escapes.
    paths = []

    def walk(node, path):
        items = node.items() if isinstance(node, dict) else enumerate(node)
        for key, value in items:
            paths.append(path + [key])
            if isinstance(value, (dict, list)):
                walk(value, path + [key])

    walk(raw, [])
    _set(raw, data.draw(st.sampled_from(paths)), data.draw(toml_values))
    try:
        built = _build(raw)
    except jpbf.SceneError as err:
        assert str(err) and "\n" not in str(err)
    else:
        assert np.all(np.isfinite(np.asarray(built.state.position)))


# ------------------------------------------------------------------ one step, random states

N, BOX, SPACING = 24, 0.2, 0.02
CONFIG = Config(
    dim=2,
    iterations=3,
    kernel_radius=2 * SPACING,
    spacing=SPACING,
    domain_min=(0.0, 0.0),
    domain_max=(BOX, BOX),
    scorr=True,
    vorticity=True,
    xsph=True,
    has_static=True,
    dtype="float32",
)


@functools.lru_cache(maxsize=1)
def compiled_step():
    search = nbr.make_search(CONFIG)
    neighbors = search.allocate(
        jnp.zeros((N, 2), jnp.float32) + jnp.arange(N)[:, None] * 0.005,
        capacity=N - 1,
        cell_capacity=N,
    )
    return jax.jit(lambda p, s, n: solver.step(p, s, n, CONFIG, search)), neighbors


@st.composite
def states(draw):
    """Uniform points, points exactly on a wall or corner, and exact copies (coincident)."""
    edge = float(np.float32(BOX))  # the wall as float32 holds it
    coordinate = st.floats(0.0, edge, width=32, **finite)
    points = []
    for i in range(N):
        kind = draw(st.sampled_from(["free", "free", "wall", "copy"] if i else ["free", "wall"]))
        if kind == "copy":
            points.append(points[draw(st.integers(0, i - 1))])
        elif kind == "wall":
            p = [draw(coordinate), draw(coordinate)]
            p[draw(st.integers(0, 1))] = draw(st.sampled_from([0.0, edge]))
            points.append(p)
        else:
            points.append([draw(coordinate), draw(coordinate)])
    static = np.asarray(draw(st.lists(st.booleans(), min_size=N, max_size=N)))
    speed = st.floats(-3.0, 3.0, width=32, **finite)
    velocity = np.asarray(
        draw(st.lists(st.tuples(speed, speed), min_size=N, max_size=N)), np.float32
    )
    velocity[static] = 0.0
    mass = 1000.0 / CONFIG.lattice.kernel_sum
    return State(
        position=jnp.asarray(points, jnp.float32),
        velocity=jnp.asarray(velocity),
        mass=jnp.full(N, mass, jnp.float32),
        static=jnp.asarray(static),
    )


@pytest.mark.float32
@settings(max_examples=30, **SETTINGS)
@given(
    states(), st.floats(1e-4, 0.02), st.floats(0.0, 10.0), st.floats(0.0, 1.0), st.floats(0.0, 1.0)
)
def test_one_step_from_any_state_is_finite_inside_and_keeps_static_particles(
    state, dt, relaxation, viscosity, vorticity
):
    step, neighbors = compiled_step()
    params = default_params(
        2, "float32", dt=dt, relaxation=relaxation, viscosity=viscosity, vorticity=vorticity
    )
    new, checked = step(params, state, neighbors)
    assert not bool(nbr.overflowed(checked))
    x, v = np.asarray(new.position), np.asarray(new.velocity)
    static = np.asarray(state.static)
    assert np.all(np.isfinite(x)) and np.all(np.isfinite(v))
    assert np.all(x >= 0.0) and np.all(x <= np.float32(BOX))
    assert np.array_equal(x[static], np.asarray(state.position)[static]) and not np.any(v[static])


@pytest.mark.float32
def test_the_property_step_compiles_once_for_any_params_and_state():
    step, neighbors = compiled_step()
    rng = np.random.default_rng(1)
    for dt, viscosity in ((1e-3, 0.0), (0.02, 0.7)):
        x = rng.uniform(0.0, BOX, (N, 2)).astype(np.float32)
        state = State(
            jnp.asarray(x),
            jnp.zeros((N, 2), jnp.float32),
            jnp.ones(N, jnp.float32),
            jnp.asarray(np.arange(N) < 3),
        )
        step(default_params(2, "float32", dt=dt, viscosity=viscosity), state, neighbors)
    assert step._cache_size() == 1
