"""Gradients through the whole rollout, constraint projection included, against central
finite differences in float64 (a small 2D tank with static walls, every term on)."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import tank_scene

import jpbf
from jpbf.physics import neighbors as nbr

STEPS = 10
# Under pytest-xdist the module's tests stay on one worker: each problem and its reverse-mode
# gradient are compiled once, not once on each worker.
pytestmark = pytest.mark.xdist_group("gradients")


@pytest.fixture(scope="module", params=["static_walls", "box_only"])
def problem(request):
    raw = tank_scene(2, spacing=0.02, depth=0.1, width=0.12)
    if request.param == "box_only":  # no static particles: the domain box is the only wall
        raw.pop("static")
    raw["physics"] = {"vorticity": 0.05, "viscosity": 0.02}
    built = jpbf.build(jpbf.validate(raw), dtype="float64")
    # Start in motion, so that every term has something to act on.
    rng = np.random.default_rng(0)
    fluid = ~np.asarray(built.state.static)
    velocity = np.where(fluid[:, None], rng.normal(0, 0.2, built.state.velocity.shape), 0.0)
    state = dataclasses.replace(built.state, velocity=jnp.asarray(velocity))
    sims = {
        mode: jpbf.simulator_for(dataclasses.replace(built.config, derivatives=mode))
        for mode in ("reverse", "forward")
    }
    neighbors = sims["reverse"].allocate_for(built.params, state, STEPS)

    def loss(params, velocity, checkpoint="step", derivatives="reverse"):
        start = dataclasses.replace(state, velocity=velocity)
        final, nbrs = sims[derivatives].rollout(
            params, start, neighbors, STEPS, checkpoint=checkpoint
        )
        w = jnp.asarray(fluid, final.position.dtype)
        value = jnp.sum(w * final.position[:, 1] ** 2) + 0.01 * jnp.sum(
            w[:, None] * final.velocity**2
        )
        return value, nbrs

    return built, state, loss


PARAMS = [
    "relaxation",
    "scorr_k",
    "scorr_n",
    "scorr_dq",
    "vorticity",
    "viscosity",
    "rest_density",
    "dt",
]


@pytest.fixture(scope="module")
def gradient(problem):
    """Reverse mode with respect to the parameters and the initial velocity, jitted once per
    problem."""
    _, _, loss = problem
    return jax.jit(jax.value_and_grad(loss, argnums=(0, 1), has_aux=True))


@pytest.fixture(scope="module")
def reverse(problem, gradient):
    built, state, _ = problem
    (value, nbrs), grads = gradient(built.params, state.velocity)
    assert not bool(nbr.overflowed(nbrs))
    return grads


@pytest.fixture(scope="module")
def value(problem):
    """The loss alone, jitted once per problem for every central difference."""
    built, state, loss = problem
    return jax.jit(lambda p, v: loss(p, v)[0])


def _central(f, x, h):
    return (f(x + h) - f(x - h)) / (2 * h)


@pytest.mark.parametrize("name", PARAMS)
def test_parameter_gradients_match_central_differences(problem, reverse, value, name):
    built, state, _ = problem
    base = float(getattr(built.params, name))
    h = 1e-6 * max(abs(base), 1e-3)
    fd = _central(lambda v: value(built.params.replace(**{name: v}), state.velocity), base, h)
    ad = float(getattr(reverse[0], name))
    assert np.isfinite(ad)
    assert ad == pytest.approx(float(fd), rel=2e-4, abs=1e-9 * max(1.0, abs(float(fd))))


def test_gradients_match_at_nearby_parameter_values(problem, gradient, value):
    # A single point can hide a kink: check every parameter again at ±3 % of its value.
    built, state, _ = problem
    for scale in (0.97, 1.03):
        moved = built.params.replace(**{n: float(getattr(built.params, n)) * scale for n in PARAMS})
        _, (grads, _) = gradient(moved, state.velocity)
        for name in PARAMS:
            base = float(getattr(moved, name))
            h = 1e-6 * max(abs(base), 1e-3)
            fd = float(
                _central(lambda v: value(moved.replace(**{name: v}), state.velocity), base, h)
            )
            assert float(getattr(grads, name)) == pytest.approx(
                fd, rel=5e-4, abs=1e-9 * max(1.0, abs(fd))
            ), (scale, name)


def test_gravity_and_initial_velocity_gradients_match_central_differences(problem, reverse, value):
    built, state, _ = problem
    g = built.params.gravity
    for axis in range(2):
        e = jnp.zeros(2).at[axis].set(1.0)
        fd = _central(
            lambda t: value(built.params.replace(gravity=g + t * e), state.velocity), 0.0, 1e-5
        )
        assert float(reverse[0].gravity[axis]) == pytest.approx(float(fd), rel=2e-4, abs=1e-10)
    direction = jnp.asarray(np.random.default_rng(1).normal(size=state.velocity.shape))
    direction = jnp.where(state.static[:, None], 0.0, direction)
    fd = _central(lambda t: value(built.params, state.velocity + t * direction), 0.0, 1e-6)
    assert float(jnp.sum(reverse[1] * direction)) == pytest.approx(float(fd), rel=2e-4)


# The checkpointing modes and forward mode do not depend on which walls hold the water: the
# box-only problem (no static particles) runs in make test-slow.
@pytest.mark.parametrize(
    "problem", ["static_walls", pytest.param("box_only", marks=pytest.mark.slow)], indirect=True
)
def test_checkpointing_modes_and_forward_mode_agree(problem, reverse):
    built, state, loss = problem
    for mode in (None, "nested"):
        grads = jax.jit(jax.grad(lambda p: loss(p, state.velocity, mode)[0]))(built.params)
        for name in PARAMS:
            np.testing.assert_allclose(getattr(grads, name), getattr(reverse[0], name), rtol=1e-9)
    # Forward mode (jacfwd over every field, the compiled calls' pure-JAX JVP) equals
    # reverse mode (their compiled VJPs).
    forward = jax.jit(jax.jacfwd(lambda p: loss(p, state.velocity, derivatives="forward")[0]))(
        built.params
    )
    for name in PARAMS + ["gravity"]:
        np.testing.assert_allclose(getattr(forward, name), getattr(reverse[0], name), rtol=1e-8)


def test_differentiating_a_compiled_out_term_warns():
    # Vorticity 0 in the scene: the term is not compiled in, so d/d(vorticity) is exactly 0.
    # Saying so at trace time, and only for the field being differentiated.
    import warnings

    raw = tank_scene(2, spacing=0.02, depth=0.1, width=0.12)
    raw["physics"] = {"viscosity": 0.02}
    built = jpbf.build(jpbf.validate(raw), dtype="float64")
    sim = jpbf.simulator_for(built.config)
    neighbors = sim.allocate(built.state)

    def loss(value, field):
        params = built.params.replace(**{field: value})
        final, _ = sim.rollout(params, built.state, neighbors, 2)
        return jnp.mean(final.position[:, 1])

    def warnings_of(field):
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            grad = jax.jit(jax.grad(loss), static_argnums=1)(jnp.float64(0.1), field)
        return float(grad), [str(w.message) for w in caught]

    grad, said = warnings_of("vorticity")
    assert (
        grad == 0.0 and len(said) == 1 and "Params.vorticity" in said[0] and "compiled" in said[0]
    )
    grad, said = warnings_of("viscosity")
    assert grad != 0.0 and not said
