"""The domain's walls as boundaries of the density constraint (`jpbf.physics.walls`): the wall term
against brute-force ghost lattices and finite differences, the compiled passes against the
pure-JAX ones, and the physics it is for: rest height in a box, no leak past a floor or under
an obstacle, and dt refinement that converges."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import reference

import jpbf
from jpbf import native
from jpbf.physics import diagnostics, solver, walls
from jpbf.physics import neighbors as nbr
from jpbf.physics.state import REFERENCE_DT, Config, State, default_params
from jpbf.scene import lattice_box

SPACING = 0.02
H = 2 * SPACING
# Jitted: a compilation for each shape, not one for each of its operations.
_wall_fraction = jax.jit(walls.wall_fraction, static_argnums=1)


def _config(dim, extent=(0.3, 0.24, 0.2), **changes):
    extent = tuple(extent)[:dim]
    return Config(
        **{
            "dim": dim,
            "iterations": 3,
            "kernel_radius": H,
            "spacing": SPACING,
            "domain_min": (0.0,) * dim,
            "domain_max": extent,
            "dtype": "float64",
            **changes,
        }
    )


@pytest.mark.parametrize("dim", [2, 3])
@pytest.mark.parametrize(
    "extent", [(0.3, 0.24, 0.2), (0.3, 0.04, 0.2)], ids=["box", "narrow"]
)  # narrow: both y walls within reach
def test_a_rest_lattice_filling_the_box_sums_to_rest_density_at_walls_and_corners(dim, extent):
    config = _config(dim, extent)
    x = lattice_box(config.domain_min, config.domain_max, SPACING)
    d2 = np.sum((x[:, None] - x[None]) ** 2, -1)
    fluid = np.sum(reference.poly6(d2, H, dim), 1) / config.lattice.kernel_sum
    phi, _ = _wall_fraction(jnp.asarray(x), config)
    ghosts = reference.wall_ghost_fraction(x, config.domain_min, config.domain_max, SPACING, H, dim)
    np.testing.assert_allclose(phi, ghosts, rtol=1e-12, atol=1e-15)  # brute-force mirrored lattice
    np.testing.assert_allclose(fluid + np.asarray(phi), 1.0, rtol=1e-12)
    # Not vacuous: the first layer misses about a fifth, a corner more (2 or 3 walls).
    assert 0.15 < 1 - np.median(fluid[np.asarray(phi) > 0]) < 0.3
    corner = np.all(np.minimum(x, np.asarray(config.domain_max) - x) < SPACING, axis=1)
    assert corner.sum() == 2**dim and np.all(fluid[corner] < 1 - 0.3)
    if extent[1] < 2 * H - SPACING and native.available():  # the compiled passes agree there too
        state = State(
            jnp.asarray(x),
            jnp.zeros(x.shape),
            jnp.full(len(x), 1000.0 / config.lattice.kernel_sum),
            jnp.zeros(len(x), bool),
        )
        idx = nbr.neighbor_indices(nbr.make_search(config).allocate(state.position))

        def moved(backend):
            c = dataclasses.replace(config, pair_backend=backend)
            return np.asarray(
                jax.jit(lambda x, p: solver.solve_density(x, idx, state, p, c))(
                    state.position * 0.97 + 0.0003, default_params(dim, "float64")
                )
            )

        moved = {b: moved(b) for b in ("native", "jax")}
        np.testing.assert_allclose(moved["native"], moved["jax"], rtol=1e-12, atol=1e-14)


@pytest.mark.parametrize("dim", [2, 3])
def test_wall_term_off_the_lattice_equals_brute_force_ghost_rows(dim):
    config = _config(dim)
    rng = np.random.default_rng(1)
    x = 0.12 + rng.uniform(-0.01, 0.01, (40, dim))  # away from every wall but the low x one
    x[:, 0] = rng.uniform(0.0, 1.2 * H, 40)
    phi, _ = _wall_fraction(jnp.asarray(x), config)
    ghosts = reference.wall_ghost_fraction(x, config.domain_min, config.domain_max, SPACING, H, dim)
    np.testing.assert_allclose(phi, ghosts, rtol=1e-11, atol=1e-14)
    assert np.all(np.diff(np.asarray(phi)[np.argsort(x[:, 0])]) <= 1e-15)  # falls off with d
    assert np.asarray(phi)[x[:, 0] >= H - SPACING / 2].max() == 0.0  # no reach past h − s/2


@pytest.mark.parametrize("dim", [2, 3])
def test_wall_gradient_equals_central_differences_in_corners(dim):
    config = _config(dim)
    rng = np.random.default_rng(2)
    x = rng.uniform(0.0, 0.9 * (H - SPACING / 2), (30, dim))  # within reach of every low wall
    x[::2] = np.asarray(config.domain_max) - x[::2]  # and the high one
    _, grad = _wall_fraction(jnp.asarray(x), config)
    step = 1e-6
    for a in range(dim):
        e = np.zeros(dim)
        e[a] = step
        plus, _ = _wall_fraction(jnp.asarray(x + e), config)
        minus, _ = _wall_fraction(jnp.asarray(x - e), config)
        np.testing.assert_allclose(
            grad[:, a], (np.asarray(plus) - np.asarray(minus)) / (2 * step), rtol=1e-6, atol=1e-6
        )
    assert np.min(np.abs(np.asarray(grad))) > 0  # every particle feels every wall it is near


def _wall_problem(dim, dtype="float64", backend="jax"):
    """Particles packed against the low walls (10 % over-dense), some static; their lists
    from the default search (the backends are checked against brute force in test_neighbors)."""
    config = _config(dim, has_static=True, pair_backend=backend, dtype=dtype)
    rng = np.random.default_rng(3)
    x = lattice_box([0.0] * dim, [0.1] * dim, SPACING) * 0.95
    x = x + rng.uniform(-0.002, 0.002, x.shape)
    x = np.clip(x, SPACING / 2, None)
    static = np.zeros(len(x), bool)
    static[::7] = True
    mass = np.full(len(x), 1000.0 / config.lattice.kernel_sum)
    state = State(
        jnp.asarray(x, dtype),
        jnp.zeros(x.shape, dtype),
        jnp.asarray(mass, dtype),
        jnp.asarray(static),
    )
    idx = nbr.neighbor_indices(nbr.make_search(config).allocate(state.position))
    return config, default_params(dim, dtype, scorr_k=0.05), state, idx


@pytest.mark.parametrize("dim", [2, 3])
def test_walls_push_fluid_back_through_the_constraint(dim):
    """A block squeezed 5 % into the low corner: with boundary walls its first layer reads
    over-dense, and the passes push the block away from the walls further than a projection
    does, to a lower density error (walls counted in both)."""
    config, params, state, idx = _wall_problem(dim)

    @jax.jit
    def multipliers(x):
        geometry = solver.pair_geometry(x, idx, config)
        rho = solver.density(geometry, state.mass, config)
        wall = solver.boundary_walls(x, config)
        return (
            solver.constraint_multiplier(
                geometry, rho, state.mass, state.dynamic, params, config, wall
            ),
            solver.constraint_multiplier(geometry, rho, state.mass, state.dynamic, params, config),
        )

    lam, plain = multipliers(state.position)
    x, dynamic = np.asarray(state.position), np.asarray(state.dynamic)
    first = dynamic & (x[:, 0] < SPACING) & np.all(x[:, 1:] < 0.06, axis=1)  # below the free top
    assert np.all(np.asarray(lam)[first] < np.asarray(plain)[first])
    moved, error = {}, {}
    for mode in ("boundary", "projection"):
        c = dataclasses.replace(config, walls=mode, iterations=12)
        passes = jax.jit(
            lambda x, c=c: solver.density_passes(c, x, idx, state.mass, state.dynamic, params)
        )
        moved[mode] = np.asarray(passes(state.position))
        density = jax.jit(
            lambda x, c=c: (
                solver.density(solver.pair_geometry(x, idx, c), state.mass, c)
                + 1000.0 * walls.wall_fraction(x, c)[0]
            )
        )
        rho = np.asarray(density(jnp.asarray(moved[mode])))
        error[mode] = np.mean(np.maximum(rho[dynamic] / 1000.0 - 1, 0))
    assert np.mean(moved["boundary"][dynamic, 0]) > np.mean(moved["projection"][dynamic, 0]) + 1e-4
    assert error["boundary"] < 0.8 * error["projection"]
    assert moved["boundary"][dynamic].min() >= SPACING / 2 - 1e-12  # kept at the margin
    np.testing.assert_array_equal(moved["boundary"][~dynamic], x[~dynamic])  # statics stay put


# float32 in 3D (the float32 template instance of the 3D walls) in make test-slow.
@pytest.mark.skipif(not native.available(), reason=str(native.unavailable_reason()))
@pytest.mark.parametrize(
    "dim, dtype",
    [
        pytest.param(2, "float32", id="float32-2"),
        pytest.param(3, "float32", id="float32-3", marks=pytest.mark.slow),
        pytest.param(2, "float64", id="float64-2"),
        pytest.param(3, "float64", id="float64-3"),
    ],
)
def test_native_passes_with_walls_equal_pure_jax(dim, dtype):
    config, params, state, idx = _wall_problem(dim, dtype, "native")
    pure = dataclasses.replace(config, pair_backend="jax")

    def run(c):
        return np.asarray(
            jax.jit(lambda p, s: solver.solve_density(s.position, idx, s, p, c))(params, state)
        )

    tolerance = dict(rtol=1e-12, atol=1e-14) if dtype == "float64" else dict(rtol=1e-5, atol=2e-6)
    compiled, jax_passes = run(config), run(pure)
    np.testing.assert_allclose(compiled, jax_passes, **tolerance)
    assert np.max(np.abs(jax_passes - np.asarray(state.position))) > 1e-4  # it moved something
    off = dataclasses.replace(config, walls="projection")
    assert np.max(np.abs(run(off) - compiled)) > 1e-4  # and the walls changed it


@pytest.mark.parametrize("backend", ["jax"] + (["native"] if native.available() else []))
def test_gradient_through_the_wall_term_equals_central_differences(backend):
    """d(loss)/d(position) and d(loss)/d(rest density) through the constraint passes of
    particles pressed into a corner, against central differences (float64)."""
    config, params, state, idx = _wall_problem(2, backend=backend)

    @jax.jit
    def loss(x, rho0):
        p = params.replace(rest_density=rho0)
        moved = solver.solve_density(x, idx, state, p, config)
        return jnp.sum(moved[:, 0] ** 2 + 0.5 * moved[:, 1] ** 2)

    x0, rho0 = state.position, jnp.asarray(1000.0)
    gx, grho = jax.jit(jax.grad(loss, argnums=(0, 1)))(x0, rho0)
    step = 1e-6
    rng = np.random.default_rng(4)
    for i in rng.choice(np.flatnonzero(np.asarray(state.dynamic) & (np.asarray(x0)[:, 0] < H)), 4):
        for a in range(2):
            e = jnp.zeros_like(x0).at[i, a].set(step)
            fd = (loss(x0 + e, rho0) - loss(x0 - e, rho0)) / (2 * step)
            np.testing.assert_allclose(gx[i, a], fd, rtol=2e-5, atol=1e-8)
    fd = (loss(x0, rho0 + 1e-3) - loss(x0, rho0 - 1e-3)) / 2e-3
    np.testing.assert_allclose(grho, fd, rtol=1e-4)
    assert abs(float(grho)) > 0


def _tank(walls_mode, depth=0.2, iterations=8, seconds=1.0, dt=0.005, **physics):
    raw = {
        "dim": 2,
        "duration": seconds,
        "domain": {"min": [0.0, 0.0], "max": [0.2, depth + 0.1], "walls": walls_mode},
        "particles": {"spacing": 0.01},
        "fluid": [{"min": [0.0, 0.0], "max": [0.2, depth]}],
        "solver": {"dt": dt, "iterations": iterations},
        "physics": physics,
        "output": {"save_every": 10**6},
    }
    built = jpbf.build(jpbf.validate(raw))
    frames = list(
        jpbf.simulator_for(built.config).frames(
            built.params, built.state, jpbf.validate(raw).steps, 10**6
        )
    )
    return built, frames[-1]


def test_water_at_rest_in_a_box_only_tank_keeps_its_height():
    """20 particles deep, 8 iterations, 1 s. The mean particle height may fall by what the
    reported compression explains (4/3 of the mean for a hydrostatic, linear profile) plus the
    free surface settling by up to half a spacing (its particles read under-dense, so the
    unilateral constraint lets them sink into the layer below); no more."""
    heights, error = {}, {}
    for mode in ("boundary", "projection"):
        built, last = _tank(mode)
        heights[mode] = (
            np.mean(last.state.position[:, 1]) / np.mean(np.asarray(built.state.position)[:, 1]) - 1
        )
        error[mode] = last.density_error_mean
        if mode == "boundary":
            assert abs(last.number_density - 1) < 0.02
    assert error["boundary"] < 0.02
    assert abs(heights["boundary"]) < 4 / 3 * error["boundary"] + 0.5 * 0.01 / 0.2
    # Projection walls let it pack onto the wall planes, and the density (walls counted) says so.
    assert heights["projection"] < -0.1 and error["projection"] > 0.05


def _leaks(raw):
    built = jpbf.build(jpbf.validate(raw))
    sim = jpbf.simulator_for(built.config)
    leak_map = diagnostics.LeakMap.build(built.state.position, built.state.static, built.config)
    frames = list(sim.frames(built.params, built.state, jpbf.validate(raw).steps, 5))
    return max(leak_map.count(f.state.position) for f in frames)


def test_a_static_floor_spanning_a_box_holds_the_water():
    def scene(mode):
        return {
            "dim": 2,
            "duration": 0.3,
            "domain": {"min": [0.0, 0.0], "max": [0.3, 0.5], "walls": mode},
            "particles": {"spacing": 0.01},
            "static": [
                {"min": [0.0, 0.1], "max": [0.3, 0.13], "name": "floor", "boundary": "particles"}
            ],
            "fluid": [{"min": [0.0, 0.13], "max": [0.3, 0.43]}],
            "solver": {"dt": 0.005, "iterations": 8},
        }

    assert _leaks(scene("boundary")) == 0
    assert _leaks(scene("projection")) > 10  # fluid slides down the wall planes past the floor


def test_an_obstacle_standing_on_the_floor_is_not_undercut():
    def scene(mode):
        raw = jpbf.scene.parse(jpbf.scene.builtin_text("dam_break_2d"))
        raw.update(duration=0.6)
        raw["domain"]["walls"] = mode
        raw["static"] = [
            {"min": [0.5, 0.0], "max": [0.6, 0.1], "name": "block", "boundary": "particles"}
        ]
        raw["solver"]["dt"] = 0.002
        return raw

    assert _leaks(scene("boundary")) == 0
    assert _leaks(scene("projection")) > 0  # fluid slides under it along the floor plane


def test_refining_dt_converges_with_s_corr_on():
    """At rest with s_corr on, halving dt down to 0.5 ms changes the height by little; with
    s_corr's per-step push of before (k not scaled with dt) the fluid inflates."""
    k = 0.01
    heights = {}
    for dt in (0.002, 0.001, 0.0005):
        built, last = _tank("boundary", depth=0.1, iterations=4, seconds=0.3, dt=dt, scorr_k=k)
        heights[dt] = (
            np.mean(last.state.position[:, 1]) / np.mean(np.asarray(built.state.position)[:, 1]) - 1
        )
    assert max(abs(h) for h in heights.values()) < 0.01
    assert abs(heights[0.0005] - heights[0.001]) < 0.005
    built, last = _tank(
        "boundary",
        depth=0.1,
        iterations=4,
        seconds=0.3,
        dt=0.0005,
        scorr_k=k * (REFERENCE_DT / 0.0005) ** 2,
    )
    before = (
        np.mean(last.state.position[:, 1]) / np.mean(np.asarray(built.state.position)[:, 1]) - 1
    )
    assert before > 0.03
