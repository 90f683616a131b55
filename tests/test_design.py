"""Design optimisation (jpbf.inverse.design): variables mapped onto the scene and back, the
gradient estimators against analytic smoothed gradients, the exact gradient through a rollout
against central differences, the harness's budgets and records, and `jpbf design` end to end."""

from __future__ import annotations

import json
import tomllib
import types

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jpbf.cli import main
from jpbf.errors import SceneError
from jpbf.inverse import design
from jpbf.physics import events
from jpbf.scene import build, validate

pytestmark = pytest.mark.xdist_group("design")

STEER = """
name = "steer"
dim = 2
steps = {steps}
[domain]
min = [0.0, 0.0]
max = [0.4, 0.2]
[particles]
spacing = 0.02
[[fluid]]
name = "water"
min = [0.0, 0.0]
max = [0.1, 0.1]
[solver]
dt = 0.01
iterations = 2
[output]
save_every = 10
[[gravity_keys]]
t = 0.0
value = [0.0, -9.81]
[[gravity_keys]]
t = 0.1
value = [0.0, -9.81]
[[gravity_keys]]
t = 0.2
value = [0.0, -9.81]
[[gravity_keys]]
t = 0.3
value = [0.0, -9.81]
"""

TARGET = ((0.25, 0.0), (0.4, 0.2))


def _scene(steps=40, overrides=None):
    data = tomllib.loads(STEER.format(steps=steps))
    scene = validate(data)
    return scene.with_overrides(overrides) if overrides else scene


def _problem(steps=40, dtype="float32", keys="gravity_keys.1-3.value.0=-6,6"):
    scene = _scene(steps)
    built = build(scene, dtype=dtype)
    objective = design.Inside(built.groups["water"], *TARGET)
    return design.Problem(built, design.parse_variables([keys]), objective, scene.steps)


@pytest.fixture(scope="module")
def steer():
    problem = _problem()
    return problem, design.Evaluators(problem)


# ----------------------------------------------------------------------------- variables


def test_variables_expand_ranges_and_refuse_bad_text():
    got = design.parse_variables(["motion.0.keys.1-3.rotation=-150,0", "physics.viscosity=0,1"])
    assert [v.key for v in got] == [
        "motion.0.keys.1.rotation",
        "motion.0.keys.2.rotation",
        "motion.0.keys.3.rotation",
        "physics.viscosity",
    ]
    assert (got[0].low, got[0].high) == (-150.0, 0.0)
    for bad in ("physics.viscosity", "physics.viscosity=1,0", "a=1,x", "g.3-1.v=0,1"):
        with pytest.raises(SceneError):
            design.parse_variables([bad])
    with pytest.raises(SceneError, match="twice"):
        design.parse_variables(["physics.viscosity=0,1", "physics.viscosity=0,2"])


def test_a_variable_outside_the_scene_is_one_clear_error():
    params = build(_scene()).params
    assert design.locate("gravity_keys.2.value.0", params) == ("gravity_values", (2, 0))
    assert design.locate("physics.viscosity", params) == ("viscosity", ())
    for key, words in [
        ("gravity_keys.4.value.0", "outside"),
        ("motion.0.keys.1.rotation", "no motion"),
        ("physics.nothing", "no design variable"),
        ("gravity_keys.x.value.0", "whole numbers"),
    ]:
        with pytest.raises(SceneError, match=words):
            design.locate(key, params)


def test_a_design_s_overrides_give_the_scene_that_scores_it(steer):
    """u → Params for the rollout, and u → the scene overrides `jpbf design` prints: the
    scene built from those overrides, at its own values, scores what u scored."""
    problem, evaluators = steer
    start_params = problem.params(jnp.asarray(problem.start, jnp.float32))
    np.testing.assert_allclose(
        np.asarray(start_params.gravity_values), np.asarray(problem.built.params.gravity_values)
    )
    u = np.array([0.9, 0.2, 0.65])
    value = evaluators.values(u[None])[0][0]
    overrides = problem.overrides(u)
    assert set(overrides) == {f"gravity_keys.{k}.value" for k in (1, 2, 3)}
    assert overrides["gravity_keys.1.value"][0] == pytest.approx(-6 + 0.9 * 12, rel=1e-6)
    again = design.Problem(
        build(_scene(overrides=overrides)),
        problem.variables,
        problem.objective,
        problem.steps,
    )
    assert again.start == pytest.approx(u, abs=1e-6)
    # to float32's rounding over 40 steps, batched against one at a time
    assert float(again.value(jnp.asarray(again.start, jnp.float32))[0]) == pytest.approx(
        value, abs=1e-5
    )


# ----------------------------------------------------------------------------- estimators


def test_both_estimators_are_unbiased_for_the_smoothed_gradient():
    """f(u) = Σ sin(ω u): the Gaussian-smoothed gradient is ω cos(ω u) e^(−ω²σ²/2). The
    first-order (mean of exact gradients) and zeroth-order (values only) estimates over many
    samples match it within four of their own standard errors, and the zeroth-order one is
    the noisier."""
    rng = np.random.default_rng(0)
    omega, sigma, u = 7.0, 0.1, np.array([0.3, 0.55, 0.8])
    z = rng.standard_normal((20000, 3))
    x = u + sigma * z
    values = np.sum(np.sin(omega * x), axis=1)
    gradients = omega * np.cos(omega * x)
    truth = omega * np.cos(omega * u) * np.exp(-0.5 * (omega * sigma) ** 2)
    g1, v1 = design.first_order(gradients)
    g0, v0 = design.zeroth_order(values, z, sigma)
    assert np.all(np.abs(g1 - truth) < 4 * np.sqrt(v1 / 3))
    assert np.all(np.abs(g0 - truth) < 4 * np.sqrt(v0 / 3))
    assert v0 > 3 * v1


def test_the_mixed_estimate_leans_on_the_less_noisy_one_and_drops_a_biased_gradient():
    """A linear f: the exact gradients do not vary, so α = 1. A step f (gradient 0 almost
    everywhere, its smoothed gradient not): the first-order estimate is biased, far outside
    the zeroth-order one's confidence, so α = 0 and the estimate is the zeroth-order one."""
    rng = np.random.default_rng(1)
    sigma, u = 0.05, np.array([0.5, 0.5])
    z = rng.standard_normal((64, 2))
    x = u + sigma * z
    slope = np.array([2.0, -1.0])
    g, alpha = design.mixed(np.tile(slope, (64, 1)), x @ slope, z, sigma)
    assert alpha == pytest.approx(1.0)
    np.testing.assert_allclose(g, slope)
    steps = (x[:, 0] > 0.5).astype(float)
    g, alpha = design.mixed(np.zeros((64, 2)), steps, z, sigma)
    assert alpha == 0.0
    # The smoothed step's gradient along u0 is the Gaussian's density at 0 over σ: 7.98.
    assert g[0] == pytest.approx(1 / (np.sqrt(2 * np.pi) * sigma), rel=0.35)


# ----------------------------------------------------------------------------- through a rollout


def test_the_exact_design_gradient_matches_central_differences():
    """d(objective)/du through 30 steps of the steered blob (float64), against central
    differences of the same rollout."""
    with jax.enable_x64(True):
        problem = _problem(steps=30, dtype="float64")
        u = np.array([0.7, 0.6, 0.4])
        grad = jax.grad(lambda v: problem.value(v)[0])(jnp.asarray(u))
        value = jax.jit(lambda v: problem.value(v)[0])
        eps = 1e-4
        for k in range(3):
            step = np.zeros(3)
            step[k] = eps
            fd = (float(value(jnp.asarray(u + step))) - float(value(jnp.asarray(u - step)))) / (
                2 * eps
            )
            assert float(grad[k]) == pytest.approx(fd, rel=2e-3, abs=1e-6), k
        assert float(jnp.max(jnp.abs(grad))) > 1e-3  # the objective moves with the design


def _flight_landing(x, v, face, g=9.81, dt=1e-5):
    """Where and when a particle's free flight from x with velocity v first crosses the
    height `face` going down, by small explicit steps (a reference for the critic)."""
    x, v, t = np.array(x, float), np.array(v, float), 0.0
    while not (x[1] <= face and v[1] <= 0.0):
        v[1] -= g * dt
        x += v * dt
        t += dt
    return x[0], t


# The critic's frames: (gravity, where a 2D vector (x, y) lies, given the frame's third
# coordinate c, the box's corners), the same flights in 2D falling along −y, mirrored to
# fall along +y, and in 3D falling along −z (the positions at y = 0.3, the velocities 0).
CRITIC_FRAMES = {
    "2d": ((0.0, -9.81), lambda x, y, c: (x, y), ((0.5, 0.0), (0.7, 0.1))),
    "2d_up": ((0.0, 9.81), lambda x, y, c: (x, -y), ((0.5, -0.1), (0.7, 0.0))),
    "3d": ((0.0, 0.0, -9.81), lambda x, y, c: (x, c, y), ((0.5, 0.2, 0.0), (0.7, 0.4, 0.1))),
}


@pytest.mark.parametrize("frame", CRITIC_FRAMES)
def test_the_inside_critic_counts_what_its_free_flight_lands_in_the_box_in_time(frame):
    """A particle's share of the critic, against its flight integrated in small steps: 1
    where it is inside the box, or lands in the box's upper face within the time left; 0
    where it lands beside the box or too late; whichever way gravity points."""
    gravity, place, (lo, hi) = CRITIC_FRAMES[frame]
    starts = [  # (position, velocity) in the 2D frame falling along −y
        ((0.1, 0.5), (1.0, 0.0)),  # lands short of the box
        ((0.1, 0.5), (1.5, 0.0)),  # lands inside it
        ((0.1, 0.5), (1.0, 2.0)),  # thrown up, lands inside it later
        ((0.1, 0.5), (3.0, 0.0)),  # flies over it
        ((0.6, 0.05), (0.0, 0.0)),  # inside already
    ]
    critic = design.Inside(np.array([True]), lo, hi, width=1e-4)
    for remaining in (2.0, 0.2):
        for k, (x, v) in enumerate(starts):
            state = types.SimpleNamespace(
                position=jnp.asarray([place(*x, 0.3)], jnp.float64),
                velocity=jnp.asarray([place(*v, 0.0)], jnp.float64),
            )
            got = float(critic.critic(state, 0.01, remaining, np.array(gravity)))
            if 0.5 < x[0] < 0.7 and 0.0 < x[1] < 0.1:
                expected = 1.0
            else:
                landing, when = _flight_landing(x, v, 0.1)
                expected = float(0.5 < landing < 0.7 and when < remaining)
            assert got == pytest.approx(expected, abs=1e-3), (k, remaining, got)


@pytest.mark.parametrize("steps, every, window", [(30, 10, 1), (25, 10, 3)])
def test_the_truncated_gradient_is_each_window_s_own_against_central_differences(
    steps, every, window
):
    """The "truncated" surrogate's gradient (float64) against the sum over windows of
    central differences of the critic at each window's end, each rolled from the window's
    start state with that state held fixed: windows of `every` steps up to the objective's
    window, the last one shorter; its objective is the plain rollout's."""
    with jax.enable_x64(True):
        scene = _scene(steps)
        built = build(scene, dtype="float64")
        objective = design.Inside(built.groups["water"], (0.25, 0.0), (0.4, 0.05), window=window)
        variables = design.parse_variables(["gravity_keys.1-3.value.0=-6,6"])
        problem = design.Problem(built, variables, objective, scene.steps)
        u = np.array([0.7, 0.6, 0.4])
        spacing, fall = built.config.spacing, problem.fall()
        grad, (value, over) = jax.grad(
            lambda v: problem.truncated(jnp.asarray(v), every), has_aux=True
        )(jnp.asarray(u))
        assert not bool(over)
        assert float(value) == pytest.approx(float(problem.value(jnp.asarray(u))[0]), abs=1e-9)

        def window_read(v, state, lists, length, end):
            params = problem.params(v)
            state, _ = problem.sim.rollout(params, state, lists, length)
            remaining = (steps - end) * built.params.dt
            gravity = events.gravity(params, state, built.config)
            return objective.critic(state, spacing, remaining, gravity, fall)

        span = steps - window + 1
        lengths = [every] * (span // every) + ([span % every] if span % every else [])
        starts, carry, end = [], (built.state, problem.neighbors), 0
        for length in lengths:
            end += length
            starts.append((carry, length, end))
            carry = problem.sim.rollout(problem.params(jnp.asarray(u)), *carry, length)
        read = jax.jit(window_read, static_argnums=(3, 4))
        eps, fd = 1e-5, np.zeros(3)
        for j in range(3):
            step = np.zeros(3)
            step[j] = eps
            for (state, lists), length, end in starts:
                up = read(jnp.asarray(u + step), state, lists, length, end)
                down = read(jnp.asarray(u - step), state, lists, length, end)
                fd[j] += (float(up) - float(down)) / (2 * eps)
        np.testing.assert_allclose(np.asarray(grad), fd, rtol=2e-3, atol=1e-6)
        assert np.max(np.abs(fd)) > 1e-3  # the critic moves with the design


def test_an_objective_without_a_critic_refuses_the_truncated_method():
    built = build(_scene(20))
    calm = design.Calm(built.groups["water"], window=5)
    variables = design.parse_variables(["gravity_keys.1-3.value.0=-6,6"])
    problem = design.Problem(built, variables, calm, 20)
    with pytest.raises(SceneError, match="no critic"):
        problem.truncated(jnp.asarray(problem.start), 10)


@pytest.mark.parametrize("method", design.METHODS)
def test_every_method_keeps_its_budget_and_its_best_so_far(steer, method):
    """Each method evaluates no more than its rollouts, records the running best of what it
    evaluated, and returns the design that scored it."""
    problem, evaluators = steer
    history = design.optimise(problem, method, rollouts=12, seed=3, evaluators=evaluators)
    assert 1 <= len(history.value) <= 12
    values = np.asarray(history.value)
    assert np.all(np.isfinite(values))
    np.testing.assert_array_equal(history.best, np.maximum.accumulate(values))
    again = evaluators.values(history.best_design[None])[0][0]
    assert again == pytest.approx(history.best[-1], abs=1e-6)
    assert np.all((history.best_design >= 0) & (history.best_design <= 1))


def test_the_smoothed_ascent_improves_on_the_scene_s_design(steer):
    """From the scene's gravity (straight down), the mixed estimator's ascent moves the blob
    toward the target: its best of 24 rollouts beats the start by a clear margin."""
    problem, evaluators = steer
    start = evaluators.values(problem.start[None])[0][0]
    history = design.optimise(
        problem, "mixed", rollouts=24, seed=0, evaluators=evaluators, learning_rate=0.1
    )
    assert history.best[-1] > start + 0.05


class _Quadratic:
    """f(u) = −Σ (u − 0.7)² in 12 dimensions and its exact gradient, as `Evaluators` gives
    them: a smooth problem, where a gradient must pay."""

    def values(self, designs):
        designs = np.atleast_2d(designs)
        return -np.sum((designs - 0.7) ** 2, axis=1), np.zeros(len(designs), bool)

    def gradients(self, designs, clipped=False):
        values, over = self.values(designs)
        return values, over, -2.0 * (np.atleast_2d(designs) - 0.7)


def test_a_gradient_injected_into_cma_es_pays_on_a_smooth_problem():
    """At 100 evaluations from u = 0.2, CMA-ES with the gradient's candidate in each
    generation ends far closer to the optimum than plain CMA-ES, by the median of 5 seeds
    (the gradient rollouts count among the evaluations)."""
    problem = types.SimpleNamespace(start=np.full(12, 0.2), dims=12)

    def median_best(method):
        return np.median(
            [
                design.optimise(
                    problem, method, rollouts=100, seed=s, evaluators=_Quadratic()
                ).best[-1]
                for s in range(5)
            ]
        )

    plain, injected = median_best("cma"), median_best("cma_gradient")
    assert injected > 0.1 * plain  # both negative: a tenth of the plain one's distance


class _TwoHills:
    """f(u) = ½ exp(−|u − 0.2|²/0.02) + exp(−|u − 0.8|²/0.02) in 2 dimensions: from u = 0.2,
    a local ascent stays on the lower hill; the higher one is reached only from elsewhere.
    Records every design it is given."""

    def __init__(self):
        self.designs = []

    def _parts(self, designs):
        designs = np.atleast_2d(designs)
        self.designs.extend(designs.tolist())
        low = 0.5 * np.exp(-np.sum((designs - 0.2) ** 2, axis=1) / 0.02)
        high = np.exp(-np.sum((designs - 0.8) ** 2, axis=1) / 0.02)
        return designs, low, high

    def values(self, designs):
        _, low, high = self._parts(designs)
        return low + high, np.zeros(len(low), bool)

    def gradients(self, designs, clipped=False):
        designs, low, high = self._parts(designs)
        grad = -(low[:, None] * (designs - 0.2) + high[:, None] * (designs - 0.8)) / 0.01
        return low + high, np.zeros(len(low), bool), grad


def test_restarts_leave_a_stalled_ascent_for_another_basin():
    """From the lower hill's top the clipped ascent stays there; `restarts` begins there too,
    then draws new starts and reaches the higher hill within 200 rollouts, by the median of
    5 seeds."""
    problem = types.SimpleNamespace(start=np.full(2, 0.2), dims=2)
    plain = design.optimise(problem, "clipped", rollouts=200, seed=0, evaluators=_TwoHills())
    assert plain.best[-1] == pytest.approx(0.5, abs=1e-3)
    bests = []
    for seed in range(5):
        hills = _TwoHills()
        history = design.optimise(
            problem, "restarts", rollouts=200, seed=seed, evaluators=hills, patience=5
        )
        evaluated = np.asarray(hills.designs[1:])  # after the warm-up call
        np.testing.assert_allclose(evaluated[0], 0.2)
        assert np.max(np.abs(evaluated[1:6] - 0.2)) < 0.1  # the first ascent stays put
        bests.append(history.best[-1])
    assert np.median(bests) > 0.99


# ----------------------------------------------------------------------------- assessment


def test_an_assessment_scores_the_design_it_is_given_and_moves_only_the_fluid(steer):
    """Offsets of zero give every draw the design's own value (and no spread); offsets move
    the fluid's start alone: moving the static particles' rows changes nothing, moving the
    fluid's does."""
    problem, evaluators = steer
    u = np.full(problem.dims, 0.7)
    own = evaluators.values(u[None])[0][0]
    still = evaluators.assess(u, draws=4, jitter=0.0)
    np.testing.assert_allclose(still.values, own, atol=1e-6)
    assert still.standard_error == 0.0 and still.mean == pytest.approx(own, abs=1e-6)
    moved = evaluators.assess(u, draws=4, jitter=0.3)
    assert moved.values.shape == (4,) and np.all(np.isfinite(moved.values))
    assert np.ptp(moved.values) > 1e-4  # the starts differ, so do the draws

    data = tomllib.loads(STEER.format(steps=20))
    data["static"] = [
        dict(name="block", min=[0.1, 0.0], max=[0.16, 0.06], boundary="particles")
    ]  # fmt: skip
    built = build(validate(data))
    objective = design.Inside(built.groups["water"], *TARGET)
    blocked = design.Problem(
        built, design.parse_variables(["gravity_keys.1-3.value.0=-6,6"]), objective, 20
    )
    static = np.asarray(built.state.static)
    assert static.any() and not static.all()
    u = jnp.asarray(np.full(blocked.dims, 0.9), jnp.float32)
    value = jax.jit(lambda offset: blocked.value(u, None, offset)[0])
    plain = value(jnp.zeros(built.state.position.shape, jnp.float32))
    shove = 0.5 * built.config.spacing
    on_static = jnp.where(jnp.asarray(static)[:, None], shove, 0.0).astype(jnp.float32)
    on_fluid = jnp.where(jnp.asarray(static)[:, None], 0.0, shove).astype(jnp.float32)
    assert float(value(on_static)) == float(plain)
    assert abs(float(value(on_fluid)) - float(plain)) > 1e-4


# ----------------------------------------------------------------------------- the command


def test_jpbf_design_writes_the_best_design_and_refuses_bad_input(tmp_path, capsys):
    path = tmp_path / "steer.toml"
    path.write_text(STEER.format(steps=20))
    out = tmp_path / "design.json"
    common = [
        "design", str(path), "--vars", "gravity_keys.1-3.value.0=-6,6",
        "--objective", "inside", "--group", "water",
    ]  # fmt: skip

    def designed(assess, out):
        options = ["--region", "0.25,0,0.4,0.2", "--method", "random,cma", "--rollouts", "8"]
        assert main(common + options + ["--assess", assess, "--out", str(out)]) == 0
        return json.loads(out.read_text())

    document = designed("0", out)
    assert {r["method"] for r in document["runs"]} == {"random", "cma"}
    best = document["best"]
    assert best["objective"] == max(max(r["best"]) for r in document["runs"])
    assert set(best["overrides"]) == {f"gravity_keys.{k}.value" for k in (1, 2, 3)}
    assert "run it: jpbf run" in capsys.readouterr().out
    # Assessed (the default), the winner is the run whose best design scores best over the
    # perturbed starts, and the file says so.
    document = designed("4", tmp_path / "assessed.json")
    scores = [r["assessed"]["mean"] for r in document["runs"]]
    assert all(len(r["assessed"]["values"]) == 4 for r in document["runs"])
    assert document["best"]["assessed"]["mean"] == max(scores)
    assert "assessed" in capsys.readouterr().out
    for extra, words in [
        (["--region", "0.25,0,0.4"], "--region expects 4 numbers"),
        (["--region", "0.25,0,0.4,0.2", "--method", "newton"], "--method: unknown newton"),
        (["--region", "0.25,0,0.4,0.2", "--assess", "1"], "--assess must be 0"),
        (["--region", "0.25,0,0.4,0.2", "--every", "0"], "--every must be at least 1"),
        (["--objective", "calm", "--method", "truncated"], "calm has none"),
    ]:
        code = main(common + extra + ["--rollouts", "4", "--out", str(tmp_path / "x.json")])
        err = capsys.readouterr().err
        assert code == 2 and words in err and len(err.strip().splitlines()) == 1
