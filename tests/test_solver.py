import jax
import jax.extend
import jax.numpy as jnp
import numpy as np
import pytest
import reference
from conftest import box_scene, random_state

import jpbf
from jpbf.physics import neighbors as nbr
from jpbf.physics import solver
from jpbf.physics.state import Config, State, default_params

SPACING = 0.02
H = 2 * SPACING
# Under pytest-xdist these tests and test_neighbors' stay on one worker: jax-md is imported
# once (seconds), and the grid search's allocation, which runs its first update operation by
# operation (each compiled for the lists' shapes), compiles those once for the tests that
# share `_setup`'s lists.
pytestmark = pytest.mark.xdist_group("neighbour_lists")


def _setup(dim, backend="grid", **flags):
    x, v, static = random_state(dim, n=80 if dim == 3 else 60, spacing=SPACING)
    config = Config(
        dim=dim,
        iterations=1,
        kernel_radius=H,
        spacing=SPACING,
        domain_min=(0.0,) * dim,
        domain_max=(0.5,) * dim,
        dtype="float64",
        has_static=True,
        neighbor_backend=backend,
        **flags,
    )
    # Fluid 10 % heavier than the lattice mass, so the jittered lattice is partly compressed.
    lattice_mass = 1000.0 / config.lattice.kernel_sum
    mass = np.where(static, 1.3, 1.1) * lattice_mass
    params = default_params(dim, "float64", vorticity=0.3, viscosity=0.05, scorr_k=0.05)
    state = State(jnp.asarray(x), jnp.asarray(v), jnp.asarray(mass), jnp.asarray(static))
    search = nbr.make_search(config)
    neighbors = search.allocate(state.position)
    return config, params, state, nbr.neighbor_indices(neighbors)


# The lists of jax-md (same format as the grid's) in 3D by default, in 2D in make test-slow.
@pytest.mark.parametrize(
    "dim, unilateral, backend",
    [
        pytest.param(2, True, "grid", id="True-grid-2"),
        pytest.param(3, True, "grid", id="True-grid-3"),
        pytest.param(2, False, "grid", id="False-grid-2"),
        pytest.param(3, False, "grid", id="False-grid-3"),
        pytest.param(2, True, "jax_md", id="True-jax_md-2", marks=pytest.mark.slow),
        pytest.param(3, True, "jax_md", id="True-jax_md-3"),
    ],
)
def test_one_iteration_equals_numpy_brute_force(dim, unilateral, backend):
    config, params, state, idx = _setup(dim, backend, unilateral=unilateral)
    x, m, static = (np.asarray(a) for a in (state.position, state.mass, state.static))

    @jax.jit
    def one_pass(position):
        geometry = solver.pair_geometry(position, idx, config)
        rho = solver.density(geometry, state.mass, config)
        lam = solver.constraint_multiplier(geometry, rho, state.mass, state.dynamic, params, config)
        return (
            rho,
            lam,
            solver.position_correction(geometry, lam, state.mass, state.dynamic, params, config),
        )

    rho, lam, dp = one_pass(state.position)
    eps = float(params.relaxation) * config.lattice.gradient_norm
    ref_rho, ref_lam, ref_dp = reference.iteration(
        x, m, static, H, dim, 1000.0, eps, float(params.scorr_k), 4.0, 0.2, unilateral
    )
    np.testing.assert_allclose(rho, ref_rho, rtol=1e-12)
    np.testing.assert_allclose(lam, ref_lam, rtol=1e-10, atol=1e-16)
    np.testing.assert_allclose(dp, ref_dp, rtol=1e-9, atol=1e-14)
    assert np.any(np.abs(ref_lam) > 0) and np.any(np.abs(ref_dp) > 0)  # not a vacuous match


@pytest.mark.parametrize("dim", [2, 3])
def test_velocity_update_equals_numpy_brute_force(dim):
    config, params, state, idx = _setup(dim, vorticity=True, xsph=True)
    dt = float(params.dt)
    # v = (x* − x)/dt must reproduce state.velocity: take x = x* − dt v.
    before = state.position - dt * state.velocity
    # Jitted: one compilation instead of each of its operations compiled on its own.
    v = jax.jit(lambda b, x: solver.update_velocity(b, x, idx, state, params, config))(
        before, state.position
    )
    ref = reference.xsph_and_vorticity(
        *(np.asarray(a) for a in (state.position, state.velocity, state.mass, state.static)),
        H,
        dim,
        1000.0,
        float(params.viscosity),
        float(params.vorticity),
        dt,
    )
    np.testing.assert_allclose(v, ref, rtol=1e-8, atol=1e-12)


@pytest.mark.parametrize("dim", [2, 3])
def test_seeding_lattice_sits_at_rest_density(dim):
    scene = jpbf.validate(box_scene(dim, spacing=0.01 if dim == 2 else 0.01))
    built = jpbf.build(scene, dtype="float64")
    config, state = built.config, built.state
    idx = nbr.neighbor_indices(nbr.make_search(config).allocate(state.position))
    density = jax.jit(
        lambda x: solver.density(solver.pair_geometry(x, idx, config), state.mass, config)
    )
    rho = np.asarray(density(state.position))
    x = np.asarray(state.position)
    lo, hi = x.min(0) + config.kernel_radius, x.max(0) - config.kernel_radius
    interior = np.all((x > lo) & (x < hi), axis=1)
    assert interior.sum() > 20
    np.testing.assert_allclose(rho[interior], 1000.0, rtol=1e-12)


def _box_2d(iterations, **changes):
    """The 2D half-metre box of the small tests below, float64 unless told."""
    fields = dict(
        dim=2,
        iterations=iterations,
        kernel_radius=H,
        spacing=SPACING,
        domain_min=(0.0, 0.0),
        domain_max=(0.5, 0.5),
        dtype="float64",
    )
    return Config(**{**fields, **changes})


def test_lone_particle_and_zero_relaxation_stay_finite():
    config = _box_2d(3)
    params = default_params(2, "float64", relaxation=0.0)
    state = State(
        jnp.asarray([[0.1, 0.1], [0.4, 0.4]]),
        jnp.zeros((2, 2)),
        jnp.full(2, 0.1),
        jnp.zeros(2, bool),
    )
    search = nbr.make_search(config)
    new, _ = solver.step(params, state, search.allocate(state.position), config, search)
    assert np.all(np.isfinite(new.position)) and np.all(np.isfinite(new.velocity))


def test_coincident_particles_separate():
    config = _box_2d(4)
    params = default_params(2, "float64", gravity=[0.0, 0.0])
    x = jnp.asarray([[0.2, 0.2]] * 3 + [[0.21, 0.2]])
    mass = jnp.full(4, 1000.0 / config.lattice.kernel_sum)
    state = State(x, jnp.zeros((4, 2)), mass, jnp.zeros(4, bool))
    search = nbr.make_search(config)
    new, _ = solver.step(params, state, search.allocate(state.position), config, search)
    p = np.asarray(new.position)
    assert np.all(np.isfinite(p))
    d = np.linalg.norm(p[:, None] - p[None], axis=-1)
    assert np.min(d[~np.eye(4, dtype=bool)]) > 1e-4
    # Momentum is kept: the pushes are antisymmetric.
    np.testing.assert_allclose(p.mean(0), np.asarray(x).mean(0), atol=1e-12)


@pytest.mark.float32
def test_pair_geometry_under_vmap_is_each_members_own_with_one_cond():
    # One member has three coincident particles, the other none: under vmap the fallback
    # direction is computed for both (one cond on the whole batch), and each member's kernel
    # values and gradients equal its own, computed alone, to the bit.
    config = _box_2d(4, dtype="float32")
    apart = jnp.asarray([[0.2, 0.2], [0.23, 0.2], [0.2, 0.23], [0.24, 0.24]], jnp.float32)
    together = jnp.asarray([[0.2, 0.2]] * 3 + [[0.21, 0.2]], jnp.float32)
    idx = jnp.asarray([[j for j in range(4) if j != i] for i in range(4)], jnp.int32)
    geometry = lambda x: solver.pair_geometry(x, idx, config)  # noqa: E731
    batched = jax.vmap(geometry)(jnp.stack([apart, together]))
    for b, x in enumerate((apart, together)):
        alone = geometry(x)
        np.testing.assert_array_equal(np.asarray(batched.w[b]), np.asarray(alone.w))
        for got, want in zip(batched.grad, alone.grad):
            np.testing.assert_array_equal(np.asarray(got[b]), np.asarray(want))
    # The coincident pairs got the fallback's full magnitude; the others none of it.
    magnitude = np.hypot(*[np.asarray(g[1]) for g in batched.grad])
    assert np.all(magnitude[:3, :2] > 0) and np.all(np.isfinite(magnitude))
    # The hash's sines run inside the cond only, not on every slot of every member.
    top = jax.make_jaxpr(jax.vmap(geometry))(jnp.stack([apart, together])).jaxpr.eqns
    assert "cond" in [e.primitive.name for e in top]
    assert "sin" not in [e.primitive.name for e in top] and "sin" in _primitives(geometry, apart)


def _primitives(fn, *args):
    jaxpr = jax.make_jaxpr(fn)(*args)
    names = []

    def walk(jp):
        for eqn in jp.eqns:
            names.append(eqn.primitive.name)
            for sub in jax.extend.core.jaxprs_in_params(eqn.params):
                walk(sub)

    walk(jaxpr.jaxpr)
    return names


def _step_fn(config):
    search = nbr.make_search(config)
    return search, lambda p, s, n: solver.step(p, s, n, config, search)


def test_switched_off_terms_are_not_in_the_compiled_step():
    x, v, static = random_state(2, n=40, n_static=0)
    state = State(jnp.asarray(x), jnp.asarray(v), jnp.full(40, 0.1), jnp.asarray(static))
    params = default_params(2, "float64", vorticity=0.1)
    # The pure-JAX passes; the native ones get the same switches as attributes (test_native_solver).
    base = dict(
        dim=2,
        iterations=2,
        kernel_radius=H,
        spacing=SPACING,
        domain_min=(0.0, 0.0),
        domain_max=(0.5, 0.5),
        dtype="float64",
        pair_backend="jax",
    )
    counts = {}
    for name, flags in {
        "all": dict(scorr=True, vorticity=True, xsph=True),
        "no_scorr": dict(scorr=False, vorticity=True, xsph=True),
        "no_vorticity": dict(scorr=True, vorticity=False, xsph=True),
        "none": dict(scorr=False, vorticity=False, xsph=False),
    }.items():
        config = Config(**base, **flags)
        search, fn = _step_fn(config)
        counts[name] = _primitives(fn, params, state, search.allocate(state.position))
    # s_corr is the only user of log/exp (its power W^n); vorticity the only cross products'
    # normalisation, which adds sqrt; XSPH and vorticity share the final geometry pass.
    assert "log" in counts["all"] and "log" not in counts["no_scorr"]
    assert counts["all"].count("sqrt") > counts["no_vorticity"].count("sqrt")
    assert len(counts["none"]) < len(counts["no_scorr"]) < len(counts["all"])
    assert len(counts["no_vorticity"]) < len(counts["all"])


def test_scene_without_static_particles_never_reads_the_static_mask():
    x, v, static = random_state(2, n=40, n_static=0)
    config = _box_2d(2, has_static=False)
    search, fn = _step_fn(config)
    state = State(jnp.asarray(x), jnp.asarray(v), jnp.full(40, 0.1), jnp.asarray(static))
    neighbors = search.allocate(state.position)
    jaxpr = jax.make_jaxpr(fn)(default_params(2, "float64"), state, neighbors)
    flat = jax.tree_util.tree_leaves((default_params(2, "float64"), state, neighbors))
    static_var = jaxpr.jaxpr.invars[[i for i, a in enumerate(flat) if a is state.static][0]]
    used = {
        v
        for eqn in jaxpr.jaxpr.eqns
        for v in eqn.invars
        if not isinstance(v, jax.extend.core.Literal)
    }
    assert static_var not in used
    # ... while a scene with static particles does use it.
    config_static = Config(**{**config.__dict__, "has_static": True})
    search, fn = _step_fn(config_static)
    jaxpr = jax.make_jaxpr(fn)(default_params(2, "float64"), state, neighbors)
    static_var = jaxpr.jaxpr.invars[[i for i, a in enumerate(flat) if a is state.static][0]]
    used = {
        v
        for eqn in jaxpr.jaxpr.eqns
        for v in eqn.invars
        if not isinstance(v, jax.extend.core.Literal)
    }
    assert static_var in used
