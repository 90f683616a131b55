"""The fit's horizon arithmetic and its landscape test, on functions with known answers."""

import math
import types

import numpy as np
import pytest

from jpbf.inverse import identify


def test_growth_recovers_an_exponential_rate_and_ignores_the_early_times():
    steps = np.arange(10, 210, 10)
    # A power law early, exponential later: the rate is fitted on the later half.
    sensitivity = np.where(steps < 100, steps**2 * 1e-3, 10.0 * np.exp(0.19 * (steps - 100)))
    rates = identify.growth(steps, sensitivity)
    assert rates["growth_per_step"] == pytest.approx(0.19, rel=1e-9)
    assert rates["steps_to_grow_e"] == pytest.approx(1 / 0.19, rel=1e-9)


def test_predictable_is_where_a_ten_percent_change_reaches_the_spread():
    # Sensitivity 0.01 at step 40 growing e^0.1 per step reaches 1 after ln(100)/0.1 steps.
    out = identify.predictable(40, 0.01, 0.1)
    assert out["predictable_steps"] == round(40 + math.log(100) / 0.1)
    assert not out["past_predictable"]
    assert identify.predictable(40, 3.0, 0.1)["past_predictable"]
    assert identify.predictable(40, 0.01, -0.05) == {"predictable_steps": None}


class _Quadratic:
    """A stand-in for `Identification`: loss profiles of a known function of x, one time."""

    def __init__(self, loss, floor=1e-12):
        self.loss, self.floor = loss, floor

    def batch_profiles(self, xs):
        return np.array([[self.loss(x)] for x in xs])

    def loss_floor(self, loss, count):
        return self.floor


@pytest.fixture
def signed(monkeypatch):
    monkeypatch.setattr(identify, "_positive", lambda ident, j: False)


def test_smoothness_tells_smooth_rough_flat_and_not_a_minimum(signed):
    at = np.array([1.0, 2.0])
    smooth = identify.smoothness(_Quadratic(lambda x: np.sum((x - at) ** 2)), at, [1])[1]
    assert smooth["ok"] and smooth["local_minimum"] and "lower" not in smooth
    # Rough: a quadratic plus a high-frequency ripple as large as the quadratic's change.
    rough = identify.smoothness(
        _Quadratic(lambda x: np.sum((x - at) ** 2) + 0.05 * np.sin(400 * x[0])), at, [1]
    )[1]
    assert not rough["ok"]
    # Flat in x[1] (this horizon does not see it): still smooth in what it sees.
    flat = identify.smoothness(_Quadratic(lambda x: (x[0] - at[0]) ** 2), at, [1])[1]
    assert flat["ok"] and flat["flat"] == [False, True]
    assert not identify.smoothness(_Quadratic(lambda x: 0.0), at, [1])[1]["ok"]
    # Off the minimum: the verdict says so and names the lower probe to restart from.
    off = identify.smoothness(_Quadratic(lambda x: np.sum((x - at - 0.15) ** 2)), at, [1])[1]
    assert not off["local_minimum"]
    assert np.sum((off["lower"] - at - 0.15) ** 2) < np.sum(0.15**2 * 2)


class _Observed(_Quadratic):
    """`_Quadratic` with an observation of known noise σ and scale (the loss is r²/scale²),
    100 values a time."""

    def __init__(self, loss, noise, scale=1.0):
        super().__init__(loss)
        self.target = types.SimpleNamespace(noise=noise, scale=scale, values=np.zeros((1, 100)))


def test_a_sharp_well_at_the_noise_is_smooth_and_a_dip_above_it_is_not(signed):
    """Past the chaos horizon the loss around the answer is a dip narrower than the probes
    (the centre at the noise, every probe 10–20 % away far above it): no parabola follows it,
    and it is the answer, not roughness. The same dip with residuals ten times the noise is
    a dip in a rough landscape, and stays rough."""
    at = np.array([1.0, 2.0])

    def dip(level):
        # level at the centre, 9 × level from 1 % away on: a point dip.
        return lambda x: level * (1 + 8 * min(1.0, np.max(np.abs(x - at)) / 0.01))

    sharp = identify.smoothness(_Observed(dip(1e-4), noise=0.01), at, [1])[1]
    assert max(sharp["parabola_misfit"]) > 0.2  # the parabola alone would call it rough
    assert sharp["ok"] and sharp["well"] == [True, True] and sharp["local_minimum"]
    above = identify.smoothness(_Observed(dip(1e-2), noise=0.01), at, [1])[1]  # RMS 0.1
    assert not above["ok"] and above["well"] == [False, False]
    unknown = identify.smoothness(_Quadratic(dip(1e-4)), at, [1])[1]  # noise not known
    assert not unknown["ok"]
    # Twice the noise's loss (RMS 1.4 σ): more than 100 residuals of noise alone leave.
    misfit = identify.smoothness(_Observed(dip(2e-4), noise=0.01), at, [1])[1]
    assert misfit["well"] == [False, False]
    # Probes that overflowed read +inf: no evidence of a well.
    blind = identify.smoothness(
        _Observed(lambda x: 1e-4 if np.allclose(x, at) else np.inf, noise=0.01), at, [1]
    )[1]
    assert blind["well"] == [False, False] and not blind["ok"]
    # A dip of less than a quarter above the centre is not a well, at the noise or not.
    shallow = identify.smoothness(
        _Observed(lambda x: 1e-4 * (1 + 0.2 * min(1.0, np.max(np.abs(x - at)) / 0.01)), 0.01),
        at,
        [1],
    )[1]
    assert shallow["well"] == [False, False]


def test_standard_errors_are_infinite_where_the_values_do_not_determine_a_parameter():
    rng = np.random.default_rng(0)
    jac = rng.normal(size=(50, 2))
    r = rng.normal(scale=0.1, size=50)
    # Against the textbook formula where it is well posed.
    sigma2 = np.sum(r**2) / 48
    expected = np.sqrt(np.diag(sigma2 * np.linalg.inv(jac.T @ jac)))
    np.testing.assert_allclose(identify._standard_errors(jac, r), expected, rtol=1e-10)
    # As many unknowns as values: nothing is known.
    assert np.all(np.isinf(identify._standard_errors(jac[:2], r[:2])))
    # Parameters 1 and 2 enter only as their sum: both unknown, parameter 0 still known.
    degenerate = np.stack([jac[:, 0], jac[:, 1], jac[:, 1]], axis=1)
    se = identify._standard_errors(degenerate, r)
    assert np.isfinite(se[0]) and np.all(np.isinf(se[1:]))


def test_standard_errors_of_clipped_observations_match_the_spread_over_noise_draws():
    # An observation clipped as occupancy is, to [0, 1]: a ramp θ·g, half of whose values
    # sit at 0 or 1, with Gaussian noise added and clipped again. θ fitted by least squares
    # (Gauss–Newton to convergence) from 400 draws: the spread of the fits against the
    # standard errors. The clipped values carry less than the noise and no information, so
    # the residual's variance under-states the noise on the values that decide θ; with the
    # known noise the errors match the spread (the Monte Carlo reference).
    rng = np.random.default_rng(1)
    g = np.linspace(-1.0, 3.0, 200)
    theta, noise = 0.8, 0.05

    def model(t):
        u = t * g
        return np.clip(u, 0, 1), np.where((u > 0) & (u < 1), g, 0.0)[:, None]

    fits, known, residual_only = [], [], []
    for _ in range(400):
        y = np.clip(model(theta)[0] + rng.normal(0, noise, g.size), 0, 1)
        t = 0.5
        for _ in range(50):
            f, jac = model(t)
            t -= float(jac[:, 0] @ (f - y) / (jac[:, 0] @ jac[:, 0]))
        f, jac = model(t)
        fits.append(t)
        known.append(identify._standard_errors(jac, f - y, noise)[0])
        residual_only.append(identify._standard_errors(jac, f - y)[0])
    spread = float(np.std(fits, ddof=1))
    assert 0.9 < spread / np.mean(known) < 1.1, (spread, np.mean(known))
    # What the residual alone claims: a clipped value keeps half the noise's mean square, so
    # with 69 % of them clipped the residual reads 0.8 of the noise (0.74 in this draw), and
    # the errors are about 1.25× too small (the ratio's Monte Carlo error here: 3.5 %).
    assert spread / np.mean(residual_only) > 1.15, (spread, np.mean(residual_only))
    # Where the residual is the larger (a model error, or noise under-stated), it is kept.
    r = rng.normal(0, 3 * noise, g.size)
    assert identify._standard_errors(model(theta)[1], r, noise)[0] == pytest.approx(
        identify._standard_errors(model(theta)[1], r)[0]
    )


def test_the_bootstrap_spread_matches_refits_where_the_loss_is_rough():
    # A rough loss, as through a chaotic rollout: a linear model g·t plus a wiggle b·sin(ωt)
    # in a direction h the data cannot tell from noise. The wiggle makes the model steep at
    # every point, so the Gauss–Newton error is small; the least-squares fit still jumps
    # from wiggle to wiggle with the noise. The Monte Carlo reference: 400 noise draws about
    # the truth, each fitted by least squares over a fine grid. The bootstrap, from each
    # of 40 of those fits alone, must match their spread; Gauss–Newton does not. Without
    # the wiggle all three agree.
    rng = np.random.default_rng(4)
    m, t0, noise = 200, 0.3, 0.2
    g = rng.normal(0, 1, m) / math.sqrt(m)
    h = rng.normal(0, 1, m)
    h -= (h @ g) / (g @ g) * g
    h /= np.linalg.norm(h)
    grid = np.linspace(-1.5, 2.1, 7201)
    for b, gauss_newton_ratio in ((0.1, (1.25, np.inf)), (0.0, (0.9, 1.1))):

        def model(t, b=b):
            return 0.5 + g * t + b * h * np.sin(40 * t), (g + 40 * b * h * np.cos(40 * t))[:, None]

        table = np.array([model(t)[0] for t in grid])
        fits, gauss_newton, boot = [], [], []
        for i in range(400):
            y = model(t0)[0] + rng.normal(0, noise, m)
            t = grid[np.argmin(np.sum((table - y) ** 2, axis=1))]
            f, jac = model(t)
            se = identify._standard_errors(jac, f - y, noise)[0]
            fits.append(t)
            gauss_newton.append(se)
            if i < 40:
                step = 8 * se / 16
                for _ in range(4):  # widened while refits reach the edge, as a fit does
                    offsets = step * np.arange(-16, 17)
                    predictions = np.array([model(t + d)[0] for d in offsets])
                    out = identify.bootstrap_spread(predictions, offsets, 16, noise, seed=i)
                    if out["at_edge"] <= 0.01:
                        break
                    step *= 2
                boot.append(out["spread"])
        spread = float(np.std(fits, ddof=1))
        low, high = gauss_newton_ratio
        assert low < spread / np.mean(gauss_newton) < high, (b, spread, np.mean(gauss_newton))
        assert 0.85 < np.mean(boot) / spread < 1.15, (b, spread, np.mean(boot))


def test_the_bootstrap_clips_its_synthetic_observations_as_the_observation_is():
    # A clipped ramp (as occupancy: a covered fraction in [0, 1], noise added, clipped
    # again). Refits to synthetic observations clipped as the real ones are scatter as fits
    # to 800 real noise draws about the truth (the Monte Carlo reference), and share their
    # bias: clipped noise is biased near 0 and 1, and so are the fits. Unclipped synthetic
    # noise would miss the bias (its shift is 0).
    rng = np.random.default_rng(6)
    g = np.linspace(-1.0, 3.0, 200)
    theta, noise, draws = 0.8, 0.15, 800
    grid = np.linspace(0.4, 1.3, 9001)
    table = np.clip(grid[:, None] * g, 0, 1)
    fits = []
    for _ in range(draws):
        y = np.clip(np.clip(theta * g, 0, 1) + rng.normal(0, noise, g.size), 0, 1)
        fits.append(grid[np.argmin(np.sum((table - y) ** 2, axis=1))])
    offsets = 0.012 * np.arange(-16, 17)
    predictions = np.clip((theta + offsets)[:, None] * g, 0, 1)
    out = identify.bootstrap_spread(predictions, offsets, 16, noise, (0.0, 1.0), draws)
    spread, bias = float(np.std(fits, ddof=1)), float(np.mean(fits)) - theta
    assert 0.85 < out["spread"] / spread < 1.15, (out, spread)
    assert out["at_edge"] == 0.0 and bias < -4 * spread / math.sqrt(draws)
    assert abs(out["shift"] - bias) < 3 * math.sqrt(2 / draws) * spread, (out, bias)


def test_standard_errors_of_a_jacobian_that_is_not_finite_are_infinite():
    # Forward mode through a rollout can give a non-finite Jacobian where the loss is finite:
    # no standard error may come out of it (an SVD of it would not even converge).
    jac = np.arange(12.0).reshape(6, 2) + 1.0
    assert np.all(np.isfinite(identify._standard_errors(jac, np.ones(6))))
    jac[2, 1] = np.nan
    assert np.all(np.isinf(identify._standard_errors(jac, np.ones(6))))


def _front_fit(tmp_path):
    """The identification of XSPH c (started at 0.03) from the front of a small 2D column run
    at c = 0.08 (20 steps, a frame every 5), float64."""
    from conftest import box_scene

    import jpbf
    from jpbf.inverse import observe
    from jpbf.io import Trajectory

    def column(viscosity):
        raw = box_scene(2, steps=20, output={"save_every": 5}, physics={"viscosity": viscosity})
        return jpbf.validate(raw)

    run = tmp_path / "run.h5"
    jpbf.run(column(0.08), run, progress=False)
    with Trajectory(run) as traj:
        front = observe.write(observe.measure(traj, "front"), tmp_path / "front.csv")
    ident, _ = identify.prepare(front, column(0.03), ["physics.viscosity"], precision="float64")
    return ident


def test_a_traced_horizon_gives_each_prefix_the_loss_gradient_and_jacobian_of_its_own(tmp_path):
    # A float64 run of a small column observed by its front every 5 steps. The fit's loss,
    # gradient and Jacobian over the first `count` times, from one compilation that serves
    # every count (the frames after the prefix skipped), against those of the prefix as a
    # target of its own (a static scan over its frames only).
    import jax
    import jax.numpy as jnp

    ident = _front_fit(tmp_path)
    x, lists, times = jnp.asarray(ident.x0), ident.lists(), len(ident.target.steps)
    assert times == 5
    for count in (2, times):
        prefix = ident.target.prefix(count)

        def residuals(y):
            got, _ = identify.measured(ident.sim, ident.params_of(y), ident.state, lists, prefix)
            return ((got - jnp.asarray(prefix.values)) / prefix.scale).ravel()

        value, grad, flags = ident._checked(x, lists, np.int32(count))
        assert not bool(flags["overflowed"]) and not bool(flags["non_finite"])
        # The references jitted (a compilation each, not one per operation).
        expected, expected_grad = jax.jit(
            jax.value_and_grad(lambda y: jnp.mean(residuals(y) ** 2))
        )(x)
        assert float(value) == pytest.approx(float(expected), rel=1e-12)
        np.testing.assert_allclose(np.asarray(grad), np.asarray(expected_grad), rtol=1e-9)
        assert float(expected_grad[0]) != 0.0
        if count < times:
            r, jac = ident.jacobian(x, count)
            np.testing.assert_allclose(r, np.asarray(jax.jit(residuals)(x)), rtol=1e-12, atol=1e-14)
            # Forward mode (the pure-JAX JVP) against reverse mode (the compiled VJPs).
            np.testing.assert_allclose(
                jac, np.asarray(jax.jit(jax.jacrev(residuals))(x)), rtol=1e-9
            )
    assert ident._checked._cache_size() == 1 and ident._jacobian._cache_size() == 1


def test_a_local_fit_that_steps_where_the_rollout_is_not_finite_stops_there(tmp_path):
    """A step of L-BFGS-B to values whose rollout is not finite ends that local fit at the
    last values it accepted (finite, and said in its message), instead of ending the whole
    fit with an error."""
    import jax.numpy as jnp

    ident = _front_fit(tmp_path)
    real = ident._checked
    cliff = float(ident.x0[0]) + 0.3  # log c: the rollout "fails" above 1.35× the start

    def checked(y, neighbors, count):
        value, grad, flags = real(y, neighbors, count)
        failed = jnp.asarray(y)[0] > cliff
        return value, grad, dict(flags, non_finite=flags["non_finite"] | failed)

    ident.__dict__["_checked"] = checked
    count = len(ident.target.steps)
    x, result = ident.local_fit(np.asarray(ident.x0, float), count, 20)
    assert not result.success and "not finite" in result.message
    assert x[0] <= cliff and np.isfinite(x[0])
    assert result.evaluations > 0


def test_a_longer_stage_may_not_trade_away_the_earlier_horizon_s_fit():
    """`earlier_fit` on a stand-in fit: a result whose loss on the accepted stage's horizon
    rises by less than three sampling spreads of that loss (√(2/M), M residuals) is taken,
    one that rises by more is refused; a known observation noise sets the level where it is
    larger than the accepted loss."""

    def stand_in(loss_there, noise=None):
        target = types.SimpleNamespace(values=np.zeros((10, 20)), noise=noise, scale=1.0)
        return types.SimpleNamespace(
            target=target,
            batch_losses=lambda xs, count: np.full(len(xs), loss_there),
            loss_floor=lambda loss, count: 0.0,
        )

    accepted = {"count": 10, "loss": 1e-3}  # 200 residuals: √(2/M) = 0.1, allowed 1.3e-3
    assert identify.earlier_fit(stand_in(1.2e-3), accepted, [0.0])["ok"]
    refused = identify.earlier_fit(stand_in(2e-3), accepted, [0.0])
    assert not refused["ok"] and refused["allowed"] == pytest.approx(1.3e-3)
    # Noise of 0.1 (of the scale): level 1e-2, allowed 1e-3 + 3e-2 · 0.1 = 4e-3.
    assert identify.earlier_fit(stand_in(2e-3, noise=0.1), accepted, [0.0])["ok"]


def test_success_needs_the_horizon_stages_to_agree_within_their_errors():
    """`stage_agreement` on a stand-in fit of one positive parameter, each stage's errors
    from its own residuals (50 of them, Gauss–Newton): stages 0.5 standard errors apart
    agree, 10 apart do not (and say so); apart by 4·10⁻⁵ in log value with errors of 10⁻¹⁰,
    as a noiseless fit at the rounding's floor, they agree."""

    def stand_in(noise):
        rng = np.random.default_rng(0)
        r = noise * rng.standard_normal(50)
        return types.SimpleNamespace(
            names=["viscosity"],
            shapes=[()],
            jacobian=lambda x, count: (r, np.ones((50, 1))),
        )

    steps = np.arange(1, 11) * 5

    def stages(delta):
        return [{"x": np.array([0.0]), "count": 3}, {"x": np.array([delta]), "count": 10}]

    fit = stand_in(0.01)  # standard error 0.01/√50 per stage, 2·10⁻³ for the pair
    assert identify.stage_agreement(fit, stages(1e-3), steps)["ok"]
    parted = identify.stage_agreement(fit, stages(0.02), steps)
    assert not parted["ok"] and "viscosity" in parted["why"] and "15 steps" in parted["why"]
    assert parted["z"]["15 steps"]["viscosity"] > 5
    assert identify.stage_agreement(stand_in(1e-9), stages(4e-5), steps)["ok"]
