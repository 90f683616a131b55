"""The compiled density-constraint iterations (`pair_backend = "native"`, passes.cc) against
the NumPy brute-force reference and the pure-JAX passes: values, derivatives (reverse, forward,
finite differences), vmap, static particles, coincident pairs and switched-off terms."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import reference
from conftest import random_state

from jpbf import native
from jpbf.physics import neighbors as nbr
from jpbf.physics import solver
from jpbf.physics.state import Config, State, default_params

pytestmark = pytest.mark.skipif(not native.available(), reason=str(native.unavailable_reason()))

SPACING = 0.02
H = 2 * SPACING


def _problem(dim, dtype="float64", iterations=3, seed=0, n=None, n_static=15, side=0.5, **flags):
    """A jittered, 10 % over-dense block with static particles (as test_solver's)."""
    n = n or (90 if dim == 3 else 70)
    x, v, static = random_state(dim, n=n, n_static=n_static, spacing=SPACING, seed=seed)
    config = Config(
        dim=dim,
        iterations=iterations,
        kernel_radius=H,
        spacing=SPACING,
        domain_min=(0.0,) * dim,
        domain_max=(side,) * dim,
        dtype=dtype,
        has_static=True,
        neighbor_backend="native",
        **flags,
    )
    lattice_mass = 1000.0 / config.lattice.kernel_sum
    mass = np.where(static, 1.3, 1.1) * lattice_mass
    params = default_params(dim, dtype, scorr_k=0.05)
    state = State(
        jnp.asarray(x, dtype), jnp.asarray(v, dtype), jnp.asarray(mass, dtype), jnp.asarray(static)
    )
    idx = nbr.neighbor_indices(nbr.make_search(config).allocate(state.position))
    return config, params, state, idx


def _passes(config, backend):
    config = dataclasses.replace(config, pair_backend=backend)
    return jax.jit(
        lambda params, x, state, idx: solver.solve_density(x, idx, state, params, config)
    )


@pytest.mark.parametrize("dim", [2, 3])
@pytest.mark.parametrize("unilateral", [True, False])
def test_one_native_pass_equals_numpy_brute_force(dim, unilateral):
    config, params, state, idx = _problem(dim, iterations=1, unilateral=unilateral)
    x, m, static = (np.asarray(a) for a in (state.position, state.mass, state.static))
    eps = float(params.relaxation) * config.lattice.gradient_norm
    _, _, ref_dp = reference.iteration(
        x, m, static, H, dim, 1000.0, eps, float(params.scorr_k), 4.0, 0.2, unilateral
    )
    moved = np.asarray(_passes(config, "native")(params, state.position, state, idx))
    np.testing.assert_allclose(moved - x, ref_dp, rtol=1e-9, atol=1e-14)
    assert np.max(np.abs(ref_dp)) > 1e-4  # not a vacuous match
    assert np.array_equal(moved[static], x[static])  # static particles never move


# Each switch is checked in 2D by default and in 3D (the same branches in the other
# dimension's template instance) in make test-slow; the default terms in both.
SLOW = pytest.mark.slow
SWITCHES = [
    pytest.param(2, dict(scorr=False), id="no-scorr-2"),
    pytest.param(3, dict(scorr=False), id="no-scorr-3", marks=SLOW),
    pytest.param(2, dict(unilateral=False), id="bilateral-2"),
    pytest.param(3, dict(unilateral=False), id="bilateral-3", marks=SLOW),
]
DEFAULTS = [pytest.param(2, dict(), id="default-2"), pytest.param(3, dict(), id="default-3")]


@pytest.mark.parametrize("dim, flags", DEFAULTS + SWITCHES)
def test_native_passes_equal_pure_jax_in_float64(dim, flags):
    config, params, state, idx = _problem(dim, **flags)
    native_passes, jax_passes = _passes(config, "native"), _passes(config, "jax")
    # A non-whole s_corr exponent takes the exp/log branch; 4 the multiplication one.
    for scorr_n in (4.0, 3.3):
        p = params.replace(scorr_n=scorr_n)
        native_x = native_passes(p, state.position, state, idx)
        jax_x = jax_passes(p, state.position, state, idx)
        np.testing.assert_allclose(native_x, jax_x, rtol=0, atol=1e-14)
        assert float(jnp.max(jnp.abs(jax_x - state.position))) > 1e-4


@pytest.mark.float32
def test_native_passes_match_pure_jax_in_float32_and_without_static():
    config, params, state, idx = _problem(3, dtype="float32", iterations=4)
    config = dataclasses.replace(config, has_static=False)
    fluid = dataclasses.replace(state, static=jnp.zeros_like(state.static))
    native_x = _passes(config, "native")(params, fluid.position, fluid, idx)
    jax_x = _passes(config, "jax")(params, fluid.position, fluid, idx)
    assert native_x.dtype == jnp.float32
    move = float(jnp.max(jnp.abs(jax_x - fluid.position)))
    assert move > 1e-4
    # float32 sums in a different order: agreement to a few ulps of the positions.
    np.testing.assert_allclose(native_x, jax_x, rtol=0, atol=2e-6)


def test_native_passes_separate_coincident_particles_and_keep_momentum():
    config = Config(
        dim=3,
        iterations=4,
        kernel_radius=H,
        spacing=SPACING,
        domain_min=(0.0,) * 3,
        domain_max=(0.5,) * 3,
        dtype="float64",
        pair_backend="native",
    )
    x = jnp.asarray([[0.2, 0.2, 0.2]] * 3 + [[0.21, 0.2, 0.2]])
    mass = jnp.full(4, 1000.0 / config.lattice.kernel_sum)
    state = State(x, jnp.zeros_like(x), mass, jnp.zeros(4, bool))
    idx = nbr.neighbor_indices(nbr.make_search(config).allocate(x))
    p = np.asarray(_passes(config, "native")(default_params(3, "float64"), x, state, idx))
    d = np.linalg.norm(p[:, None] - p[None], axis=-1)
    assert np.all(np.isfinite(p)) and np.min(d[~np.eye(4, dtype=bool)]) > 1e-4
    np.testing.assert_allclose(p.mean(0), np.asarray(x).mean(0), atol=1e-12)
    # The pure-JAX passes pick the same pseudo-random directions (float32 hash of the pair).
    q = np.asarray(_passes(config, "jax")(default_params(3, "float64"), x, state, idx))
    np.testing.assert_allclose(p, q, atol=1e-6)


def test_compiled_vjp_with_coincident_particles_equals_the_pure_jax_vjp():
    """Coincident pairs have a fixed ∇W (a hashed direction at full magnitude) and no slope:
    the compiled VJP's cotangents there are the pure-JAX VJP's."""
    config, params, state, _ = _problem(3)
    a, b, c = np.flatnonzero(~np.asarray(state.static))[:3]  # three fluid particles
    x = state.position.at[b].set(state.position[a]).at[c].set(state.position[a])
    state = dataclasses.replace(state, position=x)
    idx = nbr.neighbor_indices(nbr.make_search(config).allocate(x))
    dynamic = solver.fluid_mask(state, config)
    cotangent = jnp.asarray(np.random.default_rng(6).normal(size=x.shape))
    bars = []
    for function in (solver._native_density_passes, solver.density_passes):

        def passes(x, mass, params, function=function):
            return function(config, x, idx, mass, dynamic, params)

        bars.append(_value_and_cotangents(passes, (x, state.mass, params), cotangent)[1])
    for got, want in zip(*(jax.tree_util.tree_leaves(b) for b in bars)):
        np.testing.assert_allclose(got, want, rtol=1e-9, atol=1e-12 * float(jnp.max(jnp.abs(want))))


def _loss(config, backend, state, idx):
    passes = _passes(config, backend)
    target = state.position + 0.001

    def loss(params, x0):
        moved = passes(params, x0, state, idx)
        return jnp.sum((moved - target) ** 2 * jnp.arange(1, x0.shape[0] + 1)[:, None])

    return loss


def _directional_fd(f, x, direction, step):
    return (float(f(x + step * direction)) - float(f(x - step * direction))) / (2 * step)


def _fluid_direction(state, seed=1):
    direction = jnp.asarray(np.random.default_rng(seed).normal(size=state.position.shape))
    return jnp.where(state.static[:, None], 0.0, direction)


@pytest.mark.parametrize("dim", [2, 3])
def test_native_gradients_match_central_differences_of_the_native_values(dim):
    # Central differences of the compiled values themselves: independent of both the
    # compiled VJP and the pure-JAX passes.
    config, params, state, idx = _problem(dim)
    names = ("relaxation", "scorr_k", "scorr_n", "rest_density")
    loss = jax.jit(_loss(config, "native", state, idx))
    grads = jax.jit(jax.grad(_loss(config, "native", state, idx), argnums=(0, 1)))(
        params, state.position
    )
    for name in names:
        value = float(getattr(params, name))
        step = 1e-6 * abs(value)
        up, down = (
            loss(params.replace(**{name: value + s}), state.position) for s in (step, -step)
        )
        fd = (float(up) - float(down)) / (2 * step)
        analytic = float(getattr(grads[0], name))
        assert abs(analytic) > 0
        np.testing.assert_allclose(analytic, fd, rtol=1e-5)
    direction = _fluid_direction(state)
    fd = _directional_fd(lambda x: loss(params, x), state.position, direction, 1e-7)
    np.testing.assert_allclose(float(jnp.sum(grads[1] * direction)), fd, rtol=1e-5)


def _against_the_walls(state, config):
    """The block moved onto the domain's low corner, so that the walls' φ and ∇φ act."""
    margin = solver.walls.margin(config)
    shifted = state.position - jnp.min(state.position, axis=0) + margin
    return dataclasses.replace(state, position=shifted)


def _value_and_cotangents(function, primals, cotangent):
    """`function`'s value at `primals` and the cotangents of its inputs, the forward and the
    backward sweep in one compilation."""

    def both(primals, cotangent):
        value, pullback = jax.vjp(function, *primals)
        return value, pullback(cotangent)

    return jax.jit(both)(primals, cotangent)


@pytest.mark.parametrize(
    "dim, flags",
    DEFAULTS
    + SWITCHES
    + [
        pytest.param(2, dict(walls="projection"), id="projection-2"),
        pytest.param(3, dict(walls="projection"), id="projection-3", marks=SLOW),
    ],
)
def test_compiled_vjp_equals_the_pure_jax_vjp_in_float64(dim, flags):
    """Reverse mode on the native backend runs the compiled VJP (passes_vjp.cc's SolveVjpOne),
    written apart from the pure-JAX passes that JAX differentiates: the cotangents of the
    positions, the masses and every parameter agree, with static particles, s_corr and the
    walls' φ in play."""
    config, params, state, _ = _problem(dim, **flags)
    state = _against_the_walls(state, config)
    idx = nbr.neighbor_indices(nbr.make_search(config).allocate(state.position))
    dynamic = solver.fluid_mask(state, config)
    cotangent = jnp.asarray(np.random.default_rng(2).normal(size=state.position.shape))

    def vjp(backend):
        function = solver._native_density_passes if backend == "native" else solver.density_passes

        def passes(x, mass, params):
            return function(config, x, idx, mass, dynamic, params)

        return _value_and_cotangents(passes, (state.position, state.mass, params), cotangent)[1]

    native_bar, pure_bar = vjp("native"), vjp("jax")
    for got, want in zip(
        jax.tree_util.tree_leaves(native_bar), jax.tree_util.tree_leaves(pure_bar)
    ):
        np.testing.assert_allclose(got, want, rtol=1e-9, atol=1e-12 * float(jnp.max(jnp.abs(want))))
    assert float(jnp.max(jnp.abs(pure_bar[1]))) > 0  # the masses' cotangent is not empty
    if flags.get("walls", "boundary") == "boundary":
        near = jnp.min(state.position, axis=1) < config.kernel_radius
        assert bool(jnp.any(near & dynamic))  # fluid within the walls' reach


def test_the_compiled_vjp_skips_the_cotangents_nobody_differentiates():
    """Where the masses (or the parameters too) are constants of the differentiated
    function, the compiled VJP is told so and leaves their pair terms out: the positions'
    cotangent (and the parameters' where they are differentiated) are those of the VJP
    that computes everything, to the bit, and the kernel returns zeros for what it skipped."""
    config, params, state, idx = _problem(3)
    dynamic = solver.fluid_mask(state, config)
    cotangent = jnp.asarray(np.random.default_rng(2).normal(size=state.position.shape))
    passes = solver._native_density_passes

    def gradient(function, primals):
        both = jax.jit(lambda primals, c: jax.vjp(function, *primals)[1](c))
        hlo = both.lower(primals, cotangent).compile().as_text()
        (call,) = [line for line in hlo.splitlines() if native.DENSITY_VJP_TARGET in line]
        return both(primals, cotangent), call

    everything, call = gradient(
        lambda x, m, p: passes(config, x, idx, m, dynamic, p), (state.position, state.mass, params)
    )
    assert "mass_cotangent = true" in call and "params_cotangent = true" in call
    with_params, call = gradient(
        lambda x, p: passes(config, x, idx, state.mass, dynamic, p), (state.position, params)
    )
    assert "mass_cotangent = false" in call and "params_cotangent = true" in call
    with_masses, call = gradient(
        lambda x, m: passes(config, x, idx, m, dynamic, params), (state.position, state.mass)
    )
    assert "mass_cotangent = true" in call and "params_cotangent = false" in call
    only_positions, call = gradient(
        lambda x: passes(config, x, idx, state.mass, dynamic, params), (state.position,)
    )
    assert "mass_cotangent = false" in call and "params_cotangent = false" in call
    np.testing.assert_array_equal(with_masses[0], everything[0])
    np.testing.assert_array_equal(with_masses[1], everything[1])
    # Under vmap (the batched kernel) as well.
    pullback = jax.vmap(
        lambda c: jax.vjp(
            lambda x: passes(config, x, idx, state.mass, dynamic, params), state.position
        )[1](c)[0]
    )
    batched = jax.jit(pullback)(jnp.stack([cotangent, 2 * cotangent]))
    np.testing.assert_array_equal(batched[0], everything[0])
    np.testing.assert_array_equal(batched[1], 2 * everything[0])
    np.testing.assert_array_equal(with_params[0], everything[0])
    np.testing.assert_array_equal(only_positions[0], everything[0])
    for got, want in zip(
        jax.tree_util.tree_leaves(with_params[1]), jax.tree_util.tree_leaves(everything[2])
    ):
        np.testing.assert_array_equal(got, want)
    # The kernel itself: what it was told to skip comes back as zeros, the rest as before.
    arrays = solver._native_solve_arguments(
        config, state.position, idx, state.mass, dynamic, params
    )
    keywords = solver._native_solve_keywords(config)
    _, kept = native.density_solve_residuals(*arrays, **keywords)
    full = native.density_solve_vjp(*arrays[1:], cotangent, kept, **keywords)
    bare = native.density_solve_vjp(
        *arrays[1:], cotangent, kept, mass_cotangent=False, params_cotangent=False, **keywords
    )
    np.testing.assert_array_equal(bare[0], full[0])
    assert float(jnp.max(jnp.abs(full[1]))) > 0 and float(jnp.max(jnp.abs(full[2]))) > 0
    assert not np.any(np.asarray(bare[1])) and not np.any(np.asarray(bare[2]))


@pytest.mark.parametrize("scorr_n", [4.0, pytest.param(3.3, marks=SLOW)])
def test_compiled_vjp_in_float32_matches_the_pure_jax_vjp_in_float64(scorr_n):
    """The float32 build of the compiled VJP (its own float arithmetic, s_corr's logarithm
    for n's cotangent included) against the pure-JAX VJP in float64, for a whole exponent
    (the multiplication branch) and another (exp/log): every cotangent within float32's
    reach of the float64 one."""
    cotangents = {}
    for dtype, function in (
        ("float32", solver._native_density_passes),
        ("float64", solver.density_passes),
    ):
        config, params, state, _ = _problem(3, dtype=dtype)
        params = params.replace(scorr_n=jnp.asarray(scorr_n, dtype))
        idx = nbr.neighbor_indices(nbr.make_search(config).allocate(state.position))
        dynamic = solver.fluid_mask(state, config)
        cotangent = jnp.asarray(np.random.default_rng(2).normal(size=state.position.shape), dtype)

        def passes(x, mass, params, config=config, idx=idx, dynamic=dynamic, function=function):
            return function(config, x, idx, mass, dynamic, params)

        _, bars = _value_and_cotangents(passes, (state.position, state.mass, params), cotangent)
        cotangents[dtype] = bars
    got, want = cotangents["float32"], cotangents["float64"]
    for name in ("scorr_n", "scorr_k", "scorr_dq", "relaxation", "rest_density"):
        value, reference_value = float(getattr(got[2], name)), float(getattr(want[2], name))
        assert abs(reference_value) > 0, name
        np.testing.assert_allclose(value, reference_value, rtol=1e-4, err_msg=name)
    for leaf_got, leaf_want in ((got[0], want[0]), (got[1], want[1])):
        scale = float(jnp.max(jnp.abs(leaf_want)))
        np.testing.assert_allclose(np.asarray(leaf_got, float), leaf_want, atol=1e-4 * scale)


def test_derivatives_of_the_gradient_through_the_native_passes():
    """Reverse over reverse (Hessian-vector products, the gradient of the gradient's
    component along a direction): the compiled VJP's own derivative is the pure-JAX VJP's,
    so the product equals the pure-JAX backend's."""
    config, params, state, idx = _problem(2)
    direction = _fluid_direction(state)
    products = {}
    for backend in ("native", "jax"):
        loss = _loss(config, backend, state, idx)
        gradient = jax.grad(loss, argnums=1)
        products[backend] = jax.jit(
            jax.grad(lambda x, gradient=gradient: jnp.vdot(gradient(params, x), direction))
        )(state.position)
    scale = float(jnp.max(jnp.abs(products["jax"])))
    assert scale > 0
    np.testing.assert_allclose(products["native"], products["jax"], rtol=1e-9, atol=1e-12 * scale)


@pytest.mark.parametrize("dim", [2, 3])
def test_native_passes_split_over_threads_as_one_thread_does(dim):
    """Above 4 096 particles the passes run on two threads, and a pair whose ends belong to
    different threads sends its share across: the pure-JAX positions there too."""
    config, params, state, _ = _problem(dim, seed=5, n=4900, n_static=300, side=2.0)
    state = _against_the_walls(state, config)
    idx = nbr.neighbor_indices(nbr.make_search(config).allocate(state.position))
    native_x = _passes(config, "native")(params, state.position, state, idx)
    jax_x = _passes(config, "jax")(params, state.position, state, idx)
    np.testing.assert_allclose(native_x, jax_x, rtol=0, atol=1e-14)
    assert float(jnp.max(jnp.abs(jax_x - state.position))) > 1e-4


def test_compiled_vjp_splits_over_threads_as_one_thread_does():
    """Above 4 096 particles the compiled VJP runs on two threads, each its own share of
    the particles: the same cotangents as the pure-JAX VJP there too."""
    config, params, state, _ = _problem(2, iterations=2, seed=3, n=4900, n_static=300, side=2.0)
    state = _against_the_walls(state, config)
    idx = nbr.neighbor_indices(nbr.make_search(config).allocate(state.position))
    dynamic = solver.fluid_mask(state, config)
    cotangent = jnp.asarray(np.random.default_rng(4).normal(size=state.position.shape))
    bars = []
    for function in (solver._native_density_passes, solver.density_passes):
        _, (bar,) = _value_and_cotangents(
            lambda x, function=function: function(config, x, idx, state.mass, dynamic, params),
            (state.position,),
            cotangent,
        )
        bars.append(bar)
    np.testing.assert_allclose(bars[0], bars[1], rtol=1e-9, atol=1e-12 * float(jnp.max(bars[1])))


def test_a_checkpointed_gradient_recomputes_the_passes_once():
    """Under `jax.checkpoint` the forward sweep keeps only the positions: the passes run
    there (as the call that also writes what the VJP needs, an opaque call JAX cannot split,
    about 5 % dearer than the plain one in the dam break) and once more on the way
    back, whose kept arrays the compiled VJP reads. Without checkpointing they run once.
    The gradient is the one without checkpointing."""
    config, params, state, idx = _problem(2)
    passes = _passes(config, "native")

    def loss(x, checkpoint):
        function = jax.checkpoint(passes) if checkpoint else passes
        return jnp.sum(function(params, x, state, idx) ** 2 * jnp.arange(x.shape[0])[:, None])

    def targets(checkpoint):
        grad = jax.jit(jax.grad(loss), static_argnums=1)
        text = grad.lower(state.position, checkpoint).compile().as_text()
        calls = [native.DENSITY_TARGET, native.DENSITY_RESIDUALS_TARGET, native.DENSITY_VJP_TARGET]
        return [text.count(f'custom_call_target="{name}"') for name in calls], grad

    counts, grad = targets(True)
    assert counts == [0, 2, 1]
    assert targets(False)[0] == [0, 1, 1]
    np.testing.assert_allclose(
        grad(state.position, True), grad(state.position, False), rtol=1e-12, atol=0
    )


def test_native_forward_mode_and_vmap():
    config, params, state, idx = _problem(2)
    loss = _loss(config, "native", state, idx)
    gradient = jax.jit(jax.grad(loss))  # one compilation for every gradient taken alone below
    reverse = gradient(params, state.position)
    # Forward mode takes the pure-JAX JVP (Config.derivatives), reverse mode the compiled VJP.
    with pytest.raises(TypeError, match="forward-mode"):
        jax.jacfwd(loss)(params, state.position)
    forward_loss = _loss(dataclasses.replace(config, derivatives="forward"), "native", state, idx)
    forward = jax.jit(jax.jacfwd(forward_loss))(params, state.position)
    for name in ("relaxation", "scorr_k", "rest_density"):
        np.testing.assert_allclose(getattr(forward, name), getattr(reverse, name), rtol=1e-9)
    # vmap over parameters (the batch reaches the library as a leading dimension).
    values = jnp.asarray([0.02, 0.1, 0.5])
    passes = _passes(config, "native")
    batched = jax.vmap(lambda r: passes(params.replace(relaxation=r), state.position, state, idx))(
        values
    )
    for member, r in zip(batched, values):
        np.testing.assert_allclose(
            member, passes(params.replace(relaxation=r), state.position, state, idx), rtol=0, atol=0
        )
    assert float(jnp.max(jnp.abs(batched[0] - batched[2]))) > 1e-5
    # vmap of the gradient (the compiled VJP takes the batch as a leading dimension too).
    batched_grad = jax.vmap(lambda r: jax.grad(loss)(params.replace(relaxation=r), state.position))(
        values
    )
    for k, r in enumerate(values):
        one = gradient(params.replace(relaxation=r), state.position)
        np.testing.assert_allclose(batched_grad.rest_density[k], one.rest_density, rtol=1e-9)


def _velocity(config, backend):
    config = dataclasses.replace(config, pair_backend=backend)

    def velocity(params, x, state, idx):
        before = x - params.dt * state.velocity
        return solver.update_velocity(before, x, idx, state, params, config)

    return jax.jit(velocity)


@pytest.mark.parametrize("dim", [2, 3])
@pytest.mark.parametrize("vorticity", [False, True])
def test_native_xsph_equals_pure_jax_and_its_gradients_central_differences(dim, vorticity):
    config, params, state, idx = _problem(dim, vorticity=vorticity, xsph=True)
    params = params.replace(viscosity=0.05, vorticity=0.3)
    values = {
        b: _velocity(config, b)(params, state.position, state, idx) for b in ("native", "jax")
    }
    np.testing.assert_allclose(values["native"], values["jax"], rtol=0, atol=1e-13)
    xsph_off = _velocity(dataclasses.replace(config, xsph=False, vorticity=vorticity), "jax")
    assert (
        float(jnp.max(jnp.abs(values["jax"] - xsph_off(params, state.position, state, idx)))) > 1e-4
    )

    native_velocity = _velocity(config, "native")

    def loss(p, x):
        return jnp.sum(native_velocity(p, x, state, idx) ** 3)

    # Gradients against central differences of the native values (its tangent is the
    # pure-JAX one by construction, so comparing the two backends would prove nothing).
    grads = jax.jit(jax.grad(loss, argnums=(0, 1)))(params, state.position)
    c = float(params.viscosity)
    fd = (
        float(loss(params.replace(viscosity=c * (1 + 1e-6)), state.position))
        - float(loss(params.replace(viscosity=c * (1 - 1e-6)), state.position))
    ) / (2e-6 * c)
    np.testing.assert_allclose(float(grads[0].viscosity), fd, rtol=1e-6)
    direction = _fluid_direction(state)
    fd = _directional_fd(lambda x: loss(params, x), state.position, direction, 1e-7)
    np.testing.assert_allclose(float(jnp.sum(grads[1] * direction)), fd, rtol=1e-5)


def _xsph_problem(dim, **kwargs):
    config, params, state, _ = _problem(dim, xsph=True, **kwargs)
    idx = nbr.neighbor_indices(nbr.make_search(config).allocate(state.position))
    velocity = jnp.asarray(np.random.default_rng(6).normal(size=state.position.shape))
    return config, params.replace(viscosity=0.05), state, idx, velocity


def _xsph_function(config, backend, idx, dynamic):
    function = solver._native_xsph if backend == "native" else solver._pure_xsph

    def xsph(x, v, mass, params):
        return function(config, x, v, idx, mass, dynamic, params)

    return xsph


@pytest.mark.parametrize(
    "dim, n", [(2, None), (3, None), (2, 4900)], ids=["2D", "3D", "2D-two-threads"]
)
def test_compiled_xsph_vjp_equals_the_pure_jax_vjp_in_float64(dim, n):
    """Reverse mode through the compiled XSPH runs its own compiled VJP (xsph.cc's
    XsphVjpOne), each pair of fluid particles once: the cotangents of the positions, the
    velocities, the masses and every parameter equal the pure-JAX VJP's, with static
    particles among the neighbours; at 4 900 particles (two threads, pairs across them) too."""
    kwargs = dict(seed=7, n=4900, n_static=300, side=2.0) if n else {}
    config, params, state, idx, velocity = _xsph_problem(dim, **kwargs)
    dynamic = solver.fluid_mask(state, config)
    cotangent = jnp.asarray(np.random.default_rng(8).normal(size=state.position.shape))
    values, bars = {}, {}
    for backend in ("native", "jax"):
        values[backend], bars[backend] = _value_and_cotangents(
            _xsph_function(config, backend, idx, dynamic),
            (state.position, velocity, state.mass, params),
            cotangent,
        )
    np.testing.assert_allclose(values["native"], values["jax"], rtol=0, atol=1e-13)
    assert float(jnp.max(jnp.abs(values["jax"]))) > 1e-3
    leaves = zip(*(jax.tree_util.tree_leaves(bars[b]) for b in ("native", "jax")))
    for got, want in leaves:
        np.testing.assert_allclose(got, want, rtol=1e-9, atol=1e-12 * float(jnp.max(jnp.abs(want))))
    for k in range(3):  # x̄, v̄, m̄ carry something
        assert float(jnp.max(jnp.abs(bars["jax"][k]))) > 0
    for name in ("viscosity", "rest_density", "dt"):
        assert abs(float(getattr(bars["jax"][3], name))) > 0


def test_vmap_of_the_gradient_through_the_native_xsph():
    """The compiled VJP under vmap (the batch reaches the library as a leading dimension):
    each member's gradient is the one computed alone."""
    config, params, state, idx, velocity = _xsph_problem(3)
    dynamic = solver.fluid_mask(state, config)
    xsph = _xsph_function(config, "native", idx, dynamic)

    def gradient(c):
        p = params.replace(viscosity=c)
        return jax.grad(lambda x, p: jnp.sum(xsph(x, velocity, state.mass, p) ** 3), (0, 1))(
            state.position, p
        )

    values = jnp.asarray([0.02, 0.05, 0.2])
    batched = jax.jit(jax.vmap(gradient))(values)
    for k, c in enumerate(values):
        alone = jax.jit(gradient)(c)
        np.testing.assert_allclose(batched[0][k], alone[0], rtol=1e-12, atol=0)
        np.testing.assert_allclose(batched[1].viscosity[k], alone[1].viscosity, rtol=1e-12)
    assert float(jnp.max(jnp.abs(batched[0][0] - batched[0][2]))) > 0


def test_derivatives_of_the_gradient_through_the_native_xsph():
    """Reverse over reverse through the compiled XSPH: its VJP's derivative is the pure-JAX
    VJP's, so Hessian-vector products equal the pure-JAX backend's."""
    config, params, state, idx, velocity = _xsph_problem(2)
    dynamic = solver.fluid_mask(state, config)
    direction = _fluid_direction(state)
    products = {}
    for backend in ("native", "jax"):
        xsph = _xsph_function(config, backend, idx, dynamic)
        gradient = jax.grad(
            lambda x, xsph=xsph: jnp.sum(xsph(x, velocity, state.mass, params) ** 3)
        )
        products[backend] = jax.jit(
            jax.grad(lambda x, gradient=gradient: jnp.vdot(gradient(x), direction))
        )(state.position)
    scale = float(jnp.max(jnp.abs(products["jax"])))
    assert scale > 0
    np.testing.assert_allclose(products["native"], products["jax"], rtol=1e-9, atol=1e-12 * scale)


@pytest.mark.parametrize("dim", [2, 3])
def test_native_frame_density_equals_pure_jax_and_its_gradient_central_differences(dim):
    config, params, state, _ = _problem(dim)
    search = nbr.make_search(config)
    neighbors = search.allocate(state.position)

    def rho(backend, position):
        c = dataclasses.replace(config, pair_backend=backend)
        moved = dataclasses.replace(state, position=position)
        return solver.frame_density(moved, neighbors, c, search, 1000.0)[0]

    values = {b: jax.jit(lambda x, b=b: rho(b, x))(state.position) for b in ("native", "jax")}
    np.testing.assert_allclose(values["native"], values["jax"], rtol=1e-13)
    assert float(jnp.std(values["jax"])) > 1.0  # a jittered block: densities differ
    # The gradient against central differences of the native densities.
    loss = jax.jit(lambda x: jnp.sum(rho("native", x) ** 2))
    grad = jax.jit(jax.grad(lambda x: jnp.sum(rho("native", x) ** 2)))(state.position)
    direction = _fluid_direction(state)
    fd = _directional_fd(loss, state.position, direction, 1e-7)
    assert abs(fd) > 0
    np.testing.assert_allclose(float(jnp.sum(grad * direction)), fd, rtol=1e-6)


def test_switched_off_terms_reach_the_native_call_as_attributes():
    config, params, state, idx = _problem(2)
    for flags in (dict(scorr=True, unilateral=True), dict(scorr=False, unilateral=False)):
        c = dataclasses.replace(config, pair_backend="native", **flags)
        text = (
            jax.jit(lambda p: solver.solve_density(state.position, idx, state, p, c))
            .lower(params)
            .as_text()
        )
        assert native.DENSITY_TARGET in text
        for key, value in flags.items():
            assert f"{key} = {str(value).lower()}" in text


def test_pair_backend_names(monkeypatch):
    assert solver.resolve_pair_backend("auto", "cpu") == "native"
    assert solver.resolve_pair_backend("auto", "gpu") == "jax"
    with pytest.raises(ValueError, match="CPU only"):
        solver.resolve_pair_backend("native", "gpu")
    with pytest.raises(ValueError, match="unknown pair backend"):
        solver.resolve_pair_backend("fortran", "cpu")
    # Without the built library: auto falls back to pure JAX, an explicit native says why.
    monkeypatch.setattr(native, "available", lambda: False)
    monkeypatch.setattr(
        native, "unavailable_reason", lambda: "jpbf's compiled kernels were not built"
    )
    assert solver.resolve_pair_backend("auto", "cpu") == "jax"
    with pytest.raises(RuntimeError, match="not built"):
        solver.resolve_pair_backend("native", "cpu")


def test_native_calls_refuse_wrong_types_with_one_line():
    config, params, state, idx = _problem(2)
    with pytest.raises(Exception, match="idx must be int32"):
        jax.block_until_ready(
            native.density(state.position, idx.astype(jnp.int16), state.mass, h=H)
        )
    with pytest.raises(Exception, match="mass must have the positions' dtype"):
        jax.block_until_ready(
            native.density(state.position, idx, state.mass.astype(jnp.float32), h=H)
        )
    with pytest.raises(Exception, match="dim must be 2 or 3"):
        jax.block_until_ready(native.density(state.position[:, :1], idx, state.mass, h=H))


def test_constants_the_compiled_kernels_share_with_python():
    # The coincidence threshold is written in both languages; the kernel normalisations are
    # checked by value: a pair's compiled density against kernels.poly6 from the formulas.
    import re
    from pathlib import Path

    from jpbf.physics import kernels

    source = (Path(native.__file__).parent / "pairs.h").read_text()
    assert float(re.search(r"kCoincident = ([0-9.e+-]+);", source).group(1)) == solver._COINCIDENT
    for dim in (2, 3):
        r = 0.3 * H
        x = jnp.zeros((2, dim), jnp.float64).at[1, 0].set(r)
        idx = jnp.asarray([[1], [0]], jnp.int32)
        mass = jnp.asarray([2.0, 3.0])
        rho = np.asarray(native.density(x, idx, mass, h=H))
        w0, wr = kernels.poly6_constant(dim, H) * H**6, float(kernels.poly6(r * r, H, dim))
        np.testing.assert_allclose(rho, [2.0 * w0 + 3.0 * wr, 3.0 * w0 + 2.0 * wr], rtol=1e-12)
