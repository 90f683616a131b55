"""Stability at the extremes: each case is either physically sane or stopped with a
clear error, and each test says which.

Small 2D scenes in float32 (what `jpbf run` uses). Cases that differ only in `Params` (dt,
relaxation, XSPH c, vorticity ε) or in the state share one compiled chunk per `Config`:
neighbour lists are allocated with one fixed capacity, and every run has the same chunk length.
"""

import dataclasses
import functools

import jax
import jax.extend  # noqa: F401 (jaxprs_in_params)
import jax.numpy as jnp
import numpy as np
import pytest

import jpbf
from jpbf.physics import neighbors as nbr
from jpbf.physics import solver
from jpbf.physics.state import PARAM_DEFAULTS
from jpbf.scene import apply_overrides

S = 0.02  # spacing; h = 2 S
W, H = 0.4, 0.3  # tank interior
STEPS, CHUNK, CAPACITY = 40, 20, 40
# Energy bound: nothing in the tank can be faster than free fall from the column's top
# (0.2 m: 1.98 m/s); 1.5× that.
MAX_SPEED = 1.5 * np.sqrt(2 * 9.81 * 0.2)
# Under pytest-xdist the module's tests stay on one worker, so that each Config's chunk is
# compiled once for the whole module, not once on each worker.
pytestmark = pytest.mark.xdist_group("stability")


def tank(layers=1):
    """A water column (0.12 × 0.2 m) at the left of a tank of static particles."""
    t = layers * S
    return {
        "dim": 2,
        "steps": STEPS,
        "domain": {"min": [0.0, 0.0], "max": [W + 2 * t, H + t]},
        "particles": {"spacing": S},
        "fluid": [{"min": [t, t], "max": [t + 0.12, t + 0.2]}],
        "static": [  # particles: this module tests the static particles' limits
            {"min": [0.0, 0.0], "max": [W + 2 * t, t], "boundary": "particles"},
            {"min": [0.0, t], "max": [t, H + t], "boundary": "particles"},
            {"min": [W + t, t], "max": [W + 2 * t, H + t], "boundary": "particles"},
        ],
        "solver": {"dt": 0.005},
        "output": {"save_every": CHUNK},
    }


@functools.lru_cache(maxsize=None)
def built_tank(overrides=()):
    """The tank with scene overrides (a tuple of (key, value)); one Built per Config."""
    return jpbf.build(jpbf.validate(apply_overrides(tank(), dict(overrides))), dtype="float32")


def simulate(built, params=None, state=None, steps=STEPS):
    """Frames of a run with the shared fixed capacity, or the SimulationError that stopped it."""
    params = built.params if params is None else params
    state = built.state if state is None else state
    sim = jpbf.simulator_for(built.config)
    neighbors = sim.allocate(state, capacity=CAPACITY, cell_capacity=CAPACITY)
    try:
        return list(sim.frames(params, state, steps, CHUNK, neighbors=neighbors))
    except jpbf.SimulationError as err:
        return err


def assert_sane(built, frames, start=None):
    """Finite, inside the domain, every particle kept, static particles bit-exactly fixed."""
    start = built.state if start is None else start
    static = np.asarray(start.static)
    x0 = np.asarray(start.position)
    lo, hi = np.asarray(built.config.domain_min), np.asarray(built.config.domain_max)
    for frame in frames:
        x, v = frame.state.position, frame.state.velocity
        assert x.shape == x0.shape and np.array_equal(frame.state.static, static)
        assert np.all(np.isfinite(x)) and np.all(np.isfinite(v))
        # Against the bounds as the state's precision holds them (float32(0.3) > 0.3).
        assert np.all(x >= lo.astype(x.dtype)) and np.all(x <= hi.astype(x.dtype))
        assert np.array_equal(x[static], x0[static]) and not np.any(v[static])
        assert np.isfinite(frame.density_error_mean) and np.isfinite(frame.density_error_max)


def physical(frames, layers=1):
    """The water stays in the tank (no particle behind a wall) and no faster than free fall."""
    t = layers * S
    for frame in frames:
        fluid = frame.state.position[~frame.state.static]
        inside = (
            (fluid[:, 0] > t - S / 2) & (fluid[:, 0] < W + t + S / 2) & (fluid[:, 1] > t - S / 2)
        )
        speed = np.linalg.norm(frame.state.velocity, axis=1)
        if not inside.all() or speed.max() > MAX_SPEED:
            return False
    return True


# (id, scene overrides, Params overrides, why the water cannot stay physical or None). Every
# case must stay sane (finite, inside, counted, static fixed: no error, no NaN). Physics
# (the water stays in the tank, no faster than free fall) is asserted for every case; the
# cases past the solver's limits are expected to fail it (strict xfail, so a case that
# starts to hold shows up), with the reason the docs give for calling the setting unsafe.
TUNNELS = "a step of dt = 0.02 s or more carries fluid through the one-layer walls"
MATRIX = [
    ("dt=1e-4", (), dict(dt=1e-4), None),
    ("dt=1e-3", (), dict(dt=1e-3), None),
    ("dt=5e-3", (), dict(dt=5e-3), None),
    ("dt=0.02", (), dict(dt=0.02), TUNNELS),
    ("dt=0.05", (), dict(dt=0.05), TUNNELS),
    ("relaxation=0", (), dict(relaxation=0.0), None),
    ("relaxation=1e-6", (), dict(relaxation=1e-6), None),
    ("relaxation=10", (), dict(relaxation=10.0), None),
    (
        "relaxation=1e3",
        (),
        dict(relaxation=1e3),
        "ε of 10³ G0 makes the constraint too soft: it compresses and leaks",
    ),
    ("relaxation=1e6", (), dict(relaxation=1e6), "ε of 10⁶ G0 all but switches the constraint off"),
    ("xsph=0.5", (), dict(viscosity=0.5), None),
    ("xsph=1", (), dict(viscosity=1.0), None),
    ("xsph off", (("physics.viscosity", 0.0),), {}, None),
    ("xsph off dt=0.05", (("physics.viscosity", 0.0),), dict(dt=0.05), TUNNELS),
    ("scorr off", (("physics.scorr_k", 0.0),), {}, None),
    ("scorr off dt=0.05", (("physics.scorr_k", 0.0),), dict(dt=0.05), TUNNELS),
    ("vorticity=0.1", (("physics.vorticity", 0.1),), {}, None),
    ("vorticity=1", (("physics.vorticity", 0.1),), dict(vorticity=1.0), None),
    (
        "vorticity=10",
        (("physics.vorticity", 0.1),),
        dict(vorticity=10.0),
        "confinement this strong adds energy",
    ),
    (
        "vorticity=100",
        (("physics.vorticity", 0.1),),
        dict(vorticity=100.0),
        "confinement this strong adds energy",
    ),
    ("iterations=1", (("solver.iterations", 1),), {}, None),
    ("iterations=1 dt=0.05", (("solver.iterations", 1),), dict(dt=0.05), TUNNELS),
    ("iterations=50", (("solver.iterations", 50),), {}, None),
    ("iterations=50 dt=0.05", (("solver.iterations", 50),), dict(dt=0.05), TUNNELS),
    ("substeps=10 dt=0.05", (("solver.substeps", 10),), dict(dt=0.05), None),  # the remedy
]
CASES = {m[0]: m[1:3] for m in MATRIX}


@functools.lru_cache(maxsize=None)
def case_frames(case):
    overrides, changes = CASES[case]
    built = built_tank(overrides)
    return built, simulate(built, built.params.replace(**changes))


@pytest.mark.parametrize("case", list(CASES))
def test_extreme_settings_stay_sane(case):
    built, frames = case_frames(case)
    assert not isinstance(frames, Exception), frames
    assert_sane(built, frames)


@pytest.mark.parametrize(
    "case",
    [
        pytest.param(m[0], marks=pytest.mark.xfail(reason=m[3], strict=True)) if m[3] else m[0]
        for m in MATRIX
    ],
)
def test_extreme_settings_stay_physical(case):
    built, frames = case_frames(case)
    assert not isinstance(frames, Exception), frames
    assert physical(frames)


def test_parameter_values_share_one_compilation():
    built = built_tank()
    sim = jpbf.simulator_for(built.config)
    before = sim._held_chunk._cache_size()
    for changes in (dict(dt=0.003), dict(relaxation=0.5, viscosity=0.3)):
        assert_sane(built, simulate(built, built.params.replace(**changes), steps=CHUNK))
    assert sim._held_chunk._cache_size() == max(before, 1)


# ------------------------------------------------------------------ special geometries


def _moved(built, **positions):
    """The tank's state with some particles put at given positions."""
    x = np.asarray(built.state.position).copy()
    for i, p in positions.items():
        x[int(i[1:])] = p
    return dataclasses.replace(built.state, position=jnp.asarray(x))


def test_two_coincident_fluid_particles_separate():
    built = built_tank()
    x0 = np.asarray(built.state.position)
    state = _moved(built, p1=x0[0])  # particle 1 exactly on particle 0
    frames = simulate(built, state=state)
    assert_sane(built, frames, state)
    assert physical(frames)
    x = frames[-1].state.position
    assert np.linalg.norm(x[0] - x[1]) > 0.3 * S


def test_fluid_particle_exactly_on_a_static_particle_is_pushed_off():
    built = built_tank()
    static = np.asarray(built.state.static)
    x0 = np.asarray(built.state.position)
    wall = np.flatnonzero(static & (x0[:, 1] < S) & (x0[:, 0] > 0.3))[0]  # a floor particle
    top = np.flatnonzero(~static)[np.argmax(x0[~static, 1])]  # the column's highest particle
    state = _moved(built, **{f"p{top}": x0[wall]})
    frames = simulate(built, state=state)
    assert_sane(built, frames, state)
    assert np.linalg.norm(frames[-1].state.position[top] - x0[wall]) > 0.3 * S


def test_dense_packing_overflows_the_lists_and_is_repaired():
    built = built_tank()
    x0 = np.asarray(built.state.position)
    fluid = ~np.asarray(built.state.static)
    centre = x0[fluid].mean(axis=0)
    squeezed = np.where(fluid[:, None], centre + 0.15 * (x0 - centre), x0)  # 44× the rest density
    state = dataclasses.replace(built.state, position=jnp.asarray(squeezed))
    frames = simulate(built, state=state)
    assert_sane(built, frames, state)
    assert sum(f.reallocations for f in frames) >= 1 and frames[-1].neighbor_capacity > CAPACITY


@pytest.mark.float32
def test_everything_at_one_point_is_refused_or_repaired():
    # 60 fluid particles on one point: every list holds all of them; either repaired or refused.
    built = built_tank()
    fluid = ~np.asarray(built.state.static)
    x = np.where(fluid[:, None], [0.2, 0.15], np.asarray(built.state.position))
    state = dataclasses.replace(built.state, position=jnp.asarray(x, jnp.float32))
    frames = simulate(built, state=state)
    assert not isinstance(frames, Exception), frames
    assert_sane(built, frames, state)
    spread = frames[-1].state.position[fluid]
    assert np.min(np.linalg.norm(spread[:, None] - spread[None], axis=-1) + np.eye(fluid.sum())) > 0


def _box(fluid, static=(), domain=(0.3, 0.3), offset=0.0, **solver):
    return {
        "dim": 2,
        "steps": STEPS,
        "domain": {"min": [offset, offset], "max": [offset + domain[0], offset + domain[1]]},
        "particles": {"spacing": S},
        "fluid": [
            {"min": [offset + a, offset + b], "max": [offset + c, offset + d]}
            for a, b, c, d in fluid
        ],
        "static": [  # particles: this module tests the static particles' limits
            {
                "min": [offset + a, offset + b],
                "max": [offset + c, offset + d],
                "boundary": "particles",
            }
            for a, b, c, d in static
        ],
        "solver": {"dt": 0.005, **solver},
        "output": {"save_every": CHUNK},
    }


@pytest.fixture(scope="module")
def lone():
    return jpbf.build(jpbf.validate(_box([(0.1, 0.2, 0.1 + S, 0.2 + S)])), dtype="float32")


@pytest.mark.parametrize("relaxation", [0.1, 0.0])  # 0: λ's denominator is exactly 0
def test_lone_particle_falls_freely(lone, relaxation):
    frames = simulate(lone, lone.params.replace(relaxation=relaxation), steps=CHUNK)
    assert_sane(lone, frames)
    # Semi-implicit Euler: after k steps y = y0 − g dt² k(k+1)/2 (no neighbour, no constraint).
    k, dt, g = CHUNK, 0.005, 9.81
    y0 = 0.2 + S / 2
    assert frames[-1].state.position[0, 1] == pytest.approx(
        y0 - g * dt * dt * k * (k + 1) / 2, abs=1e-5
    )
    assert frames[-1].state.velocity[0, 1] == pytest.approx(-g * dt * k, rel=1e-4)


@pytest.mark.float32
@pytest.mark.parametrize("walls", ["boundary", "projection"])
def test_particle_exactly_on_the_walls_and_corner_stays_there(walls):
    """On the walls' planes for projection walls; half a spacing inside them (where boundary
    walls keep fluid) for boundary walls."""
    built = jpbf.build(
        jpbf.validate(
            {
                **_box([(0.1, 0.2, 0.1 + S, 0.2 + S)]),
                "domain": {"min": [0.0, 0.0], "max": [0.3, 0.3], "walls": walls},
            }
        ),
        dtype="float32",
    )
    inset = S / 2 if walls == "boundary" else 0.0
    corner = dataclasses.replace(built.state, position=jnp.asarray([[inset, inset]], jnp.float32))
    frames = simulate(built, state=corner, steps=CHUNK)
    assert_sane(built, frames, corner)
    assert np.array_equal(frames[-1].state.position, np.float32([[inset, inset]]))
    assert not np.any(frames[-1].state.velocity)
    side = dataclasses.replace(
        built.state, position=jnp.asarray([[0.3 - inset, 0.25]], jnp.float32)
    )
    frames = simulate(built, state=side, steps=CHUNK)
    assert_sane(built, frames, side)
    assert frames[-1].state.position[0, 0] == np.float32(0.3 - inset)
    assert frames[-1].state.position[0, 1] < 0.25


def test_no_particles_at_all_is_a_scene_error():
    with pytest.raises(jpbf.SceneError, match="no particles"):
        jpbf.validate(_box([]))


@pytest.mark.float32
def test_everything_static_never_moves():
    # The fluid box lies inside the static one, so the static particles replace it: no fluid.
    built = jpbf.build(
        jpbf.validate(_box([(0.1, 0.1, 0.2, 0.2)], [(0.0, 0.0, 0.3, 0.1), (0.1, 0.1, 0.2, 0.2)])),
        dtype="float32",
    )
    assert bool(np.all(np.asarray(built.state.static)))
    frames = simulate(built)
    assert_sane(built, frames)
    assert frames[-1].density_error_mean == 0.0 and frames[-1].density_error_max == 0.0


@pytest.mark.float32
def test_fluid_filling_the_whole_box_stays_calm():
    built = jpbf.build(jpbf.validate(_box([(0.0, 0.0, 0.3, 0.3)])), dtype="float32")
    frames = simulate(built)
    assert_sane(built, frames)
    # Already at rest density everywhere but at the (under-dense) box walls: nothing to do
    # but settle under gravity, slowly.
    assert np.max(np.linalg.norm(frames[-1].state.velocity, axis=1)) < 0.5
    assert frames[-1].density_error_mean < 0.02


def test_float32_far_from_the_origin_is_refused_at_build():
    scene = jpbf.validate(_box([(0.0, 0.0, 0.1, 0.1)], offset=1e4))
    # float32 rounds positions near 10⁴ m to 1 mm: a step's motion (g dt² = 0.25 mm) is lost
    # and the fluid would freeze in mid-air without any error.
    with pytest.raises(jpbf.SceneError, match="float64"):
        jpbf.build(scene, dtype="float32")
    jpbf.build(scene, dtype="float64")  # float64 resolves it


@pytest.mark.float32
def test_float32_ten_metres_from_the_origin_matches_the_origin():
    def mean_height(offset):
        built = jpbf.build(
            jpbf.validate(_box([(0.0, 0.0, 0.1, 0.1)], offset=offset)), dtype="float32"
        )
        frames = simulate(built, steps=CHUNK)
        assert_sane(built, frames)
        return np.mean(frames[-1].state.position[:, 1].astype(np.float64) - offset)

    assert mean_height(10.0) == pytest.approx(mean_height(0.0), abs=1e-3 * S)


# ------------------------------------------------------------------ tunnelling


def channel(layers=1, **solver):
    """Fluid (0.1 × 0.1 m, no gravity) in a channel of static floor and ceiling, aimed at a
    static wall `layers` thick; the wall meets floor and ceiling on the lattice (no gap)."""
    return {
        "dim": 2,
        "steps": STEPS,
        "domain": {"min": [0.0, 0.0], "max": [0.6, 0.2]},
        "particles": {"spacing": 0.01},
        "fluid": [{"min": [0.1, 0.05], "max": [0.2, 0.15]}],
        "static": [
            {"min": [0.4, 0.01], "max": [0.4 + 0.01 * layers, 0.19], "boundary": "particles"},
            {"min": [0.0, 0.0], "max": [0.6, 0.01], "boundary": "particles"},
            {"min": [0.0, 0.19], "max": [0.6, 0.2], "boundary": "particles"},
        ],
        "solver": {"dt": 0.005, **solver},
        "physics": {"gravity": [0.0, 0.0]},
        "output": {"save_every": CHUNK},
    }


def passed_through(speed, steps=STEPS, layers=1, **solver):
    """Fluid particles behind the wall after an impact at `speed` (m/s)."""
    built = jpbf.build(jpbf.validate(channel(layers, **solver)), dtype="float32")
    fluid = ~np.asarray(built.state.static)
    state = dataclasses.replace(
        built.state, velocity=jnp.asarray(np.where(fluid[:, None], [speed, 0.0], 0.0), jnp.float32)
    )
    frames = simulate(built, state=state, steps=steps)
    assert not isinstance(frames, Exception), frames
    assert_sane(built, frames, state)
    return int(np.sum(frames[-1].state.position[fluid, 0] > 0.4 + 0.01 * layers))


def test_fast_impact_tunnels_through_a_thin_wall_and_the_remedies_stop_it():
    # 5 m/s at dt = 0.005: 1.25 kernel radii per step. Measured: 66 of 100 particles pass.
    assert passed_through(5.0) >= 20
    assert passed_through(5.0, layers=2) >= 20
    # 0.31 h per substep stops it at two layers. One layer of lattice masses stays porous to
    # the impact's pressure at any substeps (measured: 2 pass at 4, 6 at 8).
    assert passed_through(5.0, layers=2, substeps=4) == 0
    assert passed_through(5.0, max_speed=0.25) == 0  # the fluid is slowed to 1 m/s instead


@pytest.mark.float32
def test_seeded_lattice_beside_static_walls_starts_at_rest_at_any_dt():
    # Lattice masses: the seed sits at ρ0 against static particles, so the first step moves
    # the fluid by gravity alone (g dt). Akinci masses make the wall's faces heavier: the seed
    # starts compressed and its correction, a distance, is a speed that grows as 1/dt.
    def first_step_speed(dt, static_mass):
        raw = apply_overrides(tank(), {"solver.dt": dt, "particles.static_mass": static_mass})
        built = jpbf.build(jpbf.validate(raw), dtype="float32")
        sim = jpbf.simulator_for(built.config)
        neighbors = sim.allocate(built.state, capacity=CAPACITY, cell_capacity=CAPACITY)
        state, _ = sim.step(built.params, built.state, neighbors)
        return float(np.max(np.linalg.norm(np.asarray(state.velocity), axis=1)))

    for dt in (4e-3, 2.5e-4):
        assert first_step_speed(dt, "lattice") < 1.5 * 9.81 * dt
    assert first_step_speed(2.5e-4, "akinci") > 10 * first_step_speed(4e-3, "lattice")


def _primitives(fn, *args, backward=False):
    """The primitives' names in `fn`'s jaxpr, nested ones too; with `backward`, a custom
    VJP's name carries its backward function's (the compiled calls have custom VJPs too)."""
    names = []

    def walk(jaxpr):
        for eqn in jaxpr.eqns:
            name = eqn.primitive.name
            if backward and "bwd" in eqn.params:
                name = f"{name}:{eqn.params['bwd']}"
            names.append(name)
            for sub in jax.extend.core.jaxprs_in_params(eqn.params):
                walk(sub)

    walk(jax.make_jaxpr(fn)(*args).jaxpr)
    return names


@pytest.mark.float32
def test_switched_off_remedies_are_not_in_the_compiled_step():
    built = jpbf.build(jpbf.validate(channel()), dtype="float32")
    counts = {}
    for name, changes in {
        "off": {},
        "max_speed": dict(max_speed=0.25),
        "substeps": dict(substeps=3),
    }.items():
        config = dataclasses.replace(built.config, **changes)
        search = nbr.make_search(config)
        neighbors = search.allocate(built.state.position)
        names = _primitives(
            lambda p, s, n: solver.step(p, s, n, config, search),
            built.params,
            built.state,
            neighbors,
        )
        counts[name] = names
    assert "rsqrt" not in counts["off"] and "rsqrt" in counts["max_speed"]  # only the clamp uses it
    loops = lambda names: sum(n in ("while", "scan") for n in names)  # noqa: E731
    assert loops(counts["substeps"]) == loops(counts["off"]) + 1
    assert "rsqrt" not in counts["substeps"]


# ------------------------------------------------------------------ gradients at the extremes

GRAD_STEPS = 6


@pytest.fixture(scope="module")
def awkward():
    """The tank with particle 1 on particle 0, the top particle on a floor particle and one
    particle exactly in the domain's corner, started in motion; and a jitted gradient of a
    rollout loss (clip passed as an argument: one compilation for every clip value)."""
    built = built_tank((("physics.vorticity", 0.1),))
    static = np.asarray(built.state.static)
    x0 = np.asarray(built.state.position)
    wall = np.flatnonzero(static & (x0[:, 1] < S) & (x0[:, 0] > 0.3))[0]
    fluid = np.flatnonzero(~static)
    top = fluid[np.argmax(x0[fluid, 1])]
    state = _moved(built, p1=x0[0], **{f"p{top}": x0[wall], f"p{fluid[-2]}": [0.0, 0.0]})
    velocity = np.where(static[:, None], 0.0, np.random.default_rng(0).normal(0, 0.5, x0.shape))
    state = dataclasses.replace(state, velocity=jnp.asarray(velocity, jnp.float32))
    sim = jpbf.simulator_for(built.config)
    neighbors = sim.allocate(state, capacity=CAPACITY, cell_capacity=CAPACITY)
    w = jnp.asarray(~static, jnp.float32)

    def loss(params, position, velocity, clip):
        start = dataclasses.replace(state, position=position, velocity=velocity)
        final, nbrs = sim.rollout(params, start, neighbors, GRAD_STEPS, clip=clip)
        return jnp.sum(w * final.position[:, 1] ** 2) + jnp.sum(
            w[:, None] * final.velocity**2
        ), nbrs

    grad = jax.jit(jax.value_and_grad(loss, argnums=(0, 1, 2), has_aux=True))
    return built, state, grad, loss


def test_gradients_are_finite_at_coincident_particles_and_walls(awkward):
    built, state, grad, _ = awkward
    (value, nbrs), (g_params, g_x, g_v) = grad(built.params, state.position, state.velocity, 1e30)
    assert not bool(nbr.overflowed(nbrs)) and np.isfinite(float(value))
    for name in ("gravity", *PARAM_DEFAULTS):  # every Params field of a scene without keys
        assert np.all(np.isfinite(np.asarray(getattr(g_params, name)))), name
    assert np.all(np.isfinite(np.asarray(g_x))) and np.all(np.isfinite(np.asarray(g_v)))
    assert float(jnp.abs(g_params.viscosity)) > 0 and float(jnp.linalg.norm(g_v)) > 0


def test_clipped_gradient_is_bounded_and_a_huge_clip_changes_nothing(awkward):
    built, state, grad, loss = awkward
    (value, _), huge = grad(built.params, state.position, state.velocity, 1e30)
    unclipped = jax.jit(jax.grad(lambda p, x, v: loss(p, x, v, None)[0], argnums=(0, 1, 2)))
    exact = unclipped(built.params, state.position, state.velocity)
    np.testing.assert_allclose(np.asarray(huge[2]), np.asarray(exact[2]), rtol=1e-5, atol=1e-7)
    np.testing.assert_allclose(
        np.asarray(huge[0].viscosity), np.asarray(exact[0].viscosity), rtol=1e-5
    )
    state_norm = lambda g: float(jnp.sqrt(jnp.sum(g[1] ** 2) + jnp.sum(g[2] ** 2)))  # noqa: E731
    bound = 0.1 * state_norm(exact)
    (clipped_value, _), clipped = grad(built.params, state.position, state.velocity, bound)
    assert float(clipped_value) == float(value)  # the forward pass is untouched
    # The initial state enters step 0 through the clip: its gradient's norm is at most the bound
    # (the global norm also counts the masses' cotangent).
    assert 0 < state_norm(clipped) <= bound * (1 + 1e-5)


def test_switched_off_clip_is_not_in_the_rollout():
    built = built_tank()
    sim = jpbf.simulator_for(built.config)
    neighbors = sim.allocate(built.state, capacity=CAPACITY, cell_capacity=CAPACITY)
    off = _primitives(
        lambda p: sim.rollout(p, built.state, neighbors, 2)[0].position,
        built.params,
        backward=True,
    )
    on = _primitives(
        lambda p: sim.rollout(p, built.state, neighbors, 2, clip=1.0)[0].position,
        built.params,
        backward=True,
    )
    assert not any("_clip_backward" in n for n in off) and any("_clip_backward" in n for n in on)
