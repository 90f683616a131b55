"""Losses against brute-force references, and parameter identification from synthetic targets."""

import os
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import box_scene

import jpbf
from jpbf.inverse import fit, losses, observe


def test_cell_occupancy_conserves_mass_and_matches_a_direct_sum():
    rng = np.random.default_rng(0)
    x = jnp.asarray(rng.uniform(0.2, 0.8, (50, 2)))
    static = jnp.zeros(50, bool).at[:5].set(True)
    grid = jax.jit(
        lambda p: observe.cell_occupancy(p, static, [0.0, 0.0], [1.0, 1.0], (20, 10), 0.05)
    )(x)
    assert float(jnp.sum(grid)) == pytest.approx(45.0, rel=1e-9)
    cx = (np.arange(20) + 0.5) / 20
    cy = (np.arange(10) + 0.5) / 10
    fx = np.exp(-0.5 * ((np.asarray(x)[:, :1] - cx) / 0.05) ** 2)
    fy = np.exp(-0.5 * ((np.asarray(x)[:, 1:] - cy) / 0.05) ** 2)
    fx /= fx.sum(1, keepdims=True)
    fy /= fy.sum(1, keepdims=True)
    direct = np.einsum("na,nb->ab", fx[5:], fy[5:])
    np.testing.assert_allclose(grid, direct, rtol=1e-10)


def test_the_fit_s_losses_are_the_observation_operators():
    """Each frame loss of `fit_trajectory` compares what the observation operator of its
    kind (`observe.Operator`, the one `jpbf observe` writes) reads on the two runs: 0 for the
    same positions, and for a shifted column the operators' own difference, directly."""
    raw = box_scene(2, spacing=0.02)
    raw["fluid"] = [{"min": [0.0, 0.0], "max": [0.12, 0.16]}]
    built = jpbf.build(jpbf.validate(raw), dtype="float64")
    config, static = built.config, built.state.static
    x = built.state.position
    y = x.at[:, 0].add(0.013)
    fluid = ~static
    h = config.kernel_radius
    for name in ("occupancy", "height", "front"):
        frame_loss = losses.frame_loss_for(name, config, static)
        op = observe.Operator.over(name, config.domain_min, config.domain_max, config.spacing, h)
        assert float(frame_loss(x, x)) == 0.0
        a, b = np.asarray(op(x, fluid)), np.asarray(op(y, fluid))
        direct = np.mean((a - b) ** 2)
        direct = direct / np.mean(b**2) if name == "occupancy" else direct / h**2
        assert float(frame_loss(x, y)) == pytest.approx(direct, rel=1e-12), name
        assert direct > 0, name
    # The front is the foremost fluid edge, 0.12 m, and 0.013 m further for the shifted run.
    front = observe.Operator.over("front", config.domain_min, config.domain_max, 0.02, h)
    assert float(front(y, fluid) - front(x, fluid)) == pytest.approx(0.013, abs=1e-9)


@pytest.fixture(scope="module")
def synthetic():
    raw = box_scene(2, spacing=0.02)
    raw["fluid"] = [{"min": [0.0, 0.0], "max": [0.12, 0.16]}]
    built = jpbf.build(jpbf.validate(raw), dtype="float64")
    sim = jpbf.simulator_for(built.config)
    steps = 25
    hidden = built.params.replace(viscosity=0.08)
    neighbors = sim.allocate_for(hidden, built.state, steps)
    target, _ = jax.jit(lambda p: sim.rollout(p, built.state, neighbors, steps))(hidden)
    return built, sim, neighbors, steps, target


def test_fit_recovers_xsph_viscosity_from_positions(synthetic):
    built, sim, neighbors, steps, target = synthetic

    def loss(params):
        final, _ = sim.rollout(params, built.state, neighbors, steps)
        return losses.position_loss(final.position, target.position, built.state.static) * 1e6

    reports = []
    result = fit.fit(
        loss,
        built.params.replace(viscosity=0.03),
        ["viscosity"],
        bounds={"viscosity": (1e-4, 1.0)},
        max_iterations=30,
        report=lambda *a: reports.append(a),
    )
    assert result.values["viscosity"] == pytest.approx(0.08, rel=0.02)
    assert result.loss_history[-1] < 1e-3 * result.loss_history[0]
    assert len(reports) == len(result.loss_history) > 0


def test_fit_recovers_gravity_from_occupancy_without_correspondence(synthetic):
    built, sim, neighbors, steps, _ = synthetic
    hidden = built.params.replace(gravity=[0.5, -7.0])
    target, _ = jax.jit(lambda p: sim.rollout(p, built.state, neighbors, steps))(hidden)
    frame_loss = losses.frame_loss_for("occupancy", built.config, built.state.static)

    def loss(params):
        final, _ = sim.rollout(params, built.state, neighbors, steps)
        return frame_loss(final.position, target.position) * 1e3

    result = fit.fit(
        loss, built.params.replace(gravity=[0.0, -9.81]), ["gravity"], max_iterations=40
    )
    np.testing.assert_allclose(result.values["gravity"], [0.5, -7.0], atol=0.15)


def test_the_front_loss_has_the_right_gradient_sign(synthetic):
    built, sim, neighbors, steps, target = synthetic

    frame_loss = losses.frame_loss_for("front", built.config, built.state.static)

    # A front further ahead than the target's: stronger +x gravity must increase the loss.
    def loss(gx):
        p = built.params.replace(gravity=jnp.stack([gx, built.params.gravity[1]]))
        final, _ = sim.rollout(p, built.state, neighbors, steps)
        return frame_loss(final.position, target.position)

    assert float(jax.jit(jax.grad(loss))(jnp.asarray(0.5))) > 0


def _target_run(tmp_path, physics=None):
    """A small 2D column written as a scene file and run into a float64 target trajectory
    with `jpbf run` (30 steps, a frame every 10): (scene file, target file)."""
    from jpbf import cli
    from jpbf import scene as sc

    raw = box_scene(2, spacing=0.02)
    raw["fluid"] = [{"min": [0.0, 0.0], "max": [0.12, 0.16]}]
    raw["steps"], raw["output"] = 30, {"save_every": 10}
    if physics:
        raw["physics"] = physics
    scene_file = tmp_path / "scene.toml"
    scene_file.write_text(sc.dump_toml(raw))
    target = tmp_path / "target.h5"
    run = ["run", str(scene_file), "--out", str(target), "--precision", "float64", "--quiet"]
    assert cli.main(run) == 0
    return scene_file, target


def test_jpbf_fit_recovers_viscosity_from_a_trajectory_file(tmp_path, capsys, monkeypatch):
    import json

    from jpbf import cli
    from jpbf import scene as sc

    scene_file, target = _target_run(tmp_path, {"viscosity": 0.08})
    out = tmp_path / "fit.json"
    code = cli.main(
        [
            "fit",
            str(target),
            "--scene",
            str(scene_file),
            "--params",
            "physics.viscosity",
            "--set",
            "physics.viscosity=0.03",
            "--design-points",
            "8",
            "--starts",
            "2",
            "--out",
            str(out),
        ]
    )
    printed = capsys.readouterr().out
    assert code == 0, printed
    assert "design: 8 sobol points" in printed
    document = json.loads(out.read_text())
    assert document["kind"] == "positions" and document["success"], document["reason"]
    assert document["values"]["physics.viscosity"] == pytest.approx(0.08, rel=0.02)
    assert len(document["grad_norm_history"]) == len(document["loss_history"])

    # Multiple shooting: three one-frame windows, each restarted from the stored frame.
    code = cli.main(
        [
            "fit",
            str(target),
            "--scene",
            str(scene_file),
            "--params",
            "physics.viscosity",
            "--set",
            "physics.viscosity=0.03",
            "--window",
            "1",
            "--out",
            str(out),
            "--force",
        ]
    )
    assert code == 0, capsys.readouterr().err
    assert "iteration 1: loss" in capsys.readouterr().out
    windowed = json.loads(out.read_text())
    assert windowed["windows"] == 3 and windowed["window"] == 1 and windowed["reallocations"] == 0
    assert windowed["loss_history"][-1] < windowed["loss_history"][0]
    assert windowed["values"]["physics.viscosity"] == pytest.approx(0.08, rel=0.02)

    # Overflow during a fit is repaired: lists that are too small the first time are grown.
    sizes = []
    real = fit.allocate_windows

    def too_small_at_first(sim, params, starts, steps, grow=1.0):
        lists = real(sim, params, starts, steps, grow)
        sizes.append(lists.idx.shape[-1])
        if len(sizes) == 1:
            lists = real(sim, params, starts, steps, 0.2)
        return lists

    monkeypatch.setattr(fit, "allocate_windows", too_small_at_first)
    capsys.readouterr()
    scene = sc.load(str(scene_file), {"physics.viscosity": 0.03})
    result, info = fit.fit_trajectory(target, scene, ["physics.viscosity"], window=1)
    assert info["reallocations"] == 1 and len(sizes) == 2 and not info["neighbors_overflowed"]
    assert result.values["viscosity"] == pytest.approx(0.08, rel=0.02)
    # Bad input: a key that cannot be fitted, and a starting value of 0 in log space.
    assert (
        cli.main(
            [
                "fit",
                str(target),
                "--scene",
                str(scene_file),
                "--params",
                "physics.viscosty",
                "--out",
                str(tmp_path / "x.json"),
            ]
        )
        == 2
    )
    assert "did you mean 'physics.viscosity'" in capsys.readouterr().err
    assert (
        cli.main(
            [
                "fit",
                str(target),
                "--scene",
                str(scene_file),
                "--params",
                "physics.vorticity",
                "--out",
                str(tmp_path / "x.json"),
            ]
        )
        == 2
    )
    assert "positive starting value" in capsys.readouterr().err


def test_checked_gradient_flags_overflow_and_non_finite_values(synthetic):
    built, sim, neighbors, steps, target = synthetic

    def loss(params, nbrs):
        final, nbrs = sim.rollout(params, built.state, nbrs, 5)
        return losses.position_loss(final.position, target.position, built.state.static), nbrs

    checked = jax.jit(fit.checked_value_and_grad(loss))
    value, grads, flags = checked(built.params, neighbors)
    assert not bool(flags["overflowed"]) and not bool(flags["non_finite"])
    assert np.isfinite(float(grads.viscosity))
    fit.raise_if_flagged(flags)  # nothing flagged: no error

    truncated = sim.allocate(built.state, capacity=3)
    _, _, flags = checked(built.params, truncated)
    assert bool(flags["overflowed"])
    with pytest.raises(fit.GradientError, match="overflowed") as info:
        fit.raise_if_flagged(flags)
    assert info.value.reason == "overflowed"

    # A NaN time step: the particles go to NaN (whether the search then also reports an
    # overflow depends on the backend; either way the error says the values were not finite).
    _, _, flags = checked(built.params.replace(dt=jnp.nan), neighbors)
    assert bool(flags["non_finite"])
    with pytest.raises(fit.GradientError, match="not finite"):
        fit.raise_if_flagged(flags)
    # A loss that is NaN with the lists intact.
    nan_loss = lambda p, n: (loss(p, n)[0] + jnp.sqrt(-p.viscosity), n)  # noqa: E731
    _, _, flags = jax.jit(fit.checked_value_and_grad(nan_loss))(built.params, neighbors)
    assert bool(flags["non_finite"]) and not bool(flags["overflowed"])
    with pytest.raises(fit.GradientError, match="not finite") as info:
        fit.raise_if_flagged(flags)
    assert info.value.reason == "non_finite"

    # `fit` refuses to hand a flagged evaluation to the optimiser.
    with pytest.raises(fit.GradientError) as info:
        fit.fit(
            lambda p: loss(p, truncated),
            built.params.replace(viscosity=0.03),
            ["viscosity"],
            max_iterations=2,
            has_aux=True,
        )
    assert info.value.reason == "overflowed" and info.value.evaluations == 1


def test_shooting_windows_equal_separate_rollouts(synthetic):
    """A windowed loss is the mean over windows of plain rollout losses from each start."""
    built, sim, neighbors, steps, target = synthetic
    params = built.params
    every, window = 5, 2
    run = jax.jit(lambda p, s: sim.rollout(p, s, neighbors, every))
    states, s = [built.state], built.state
    for _ in range(2 * window):
        s, _ = run(params, s)
        states.append(s)
    observed = jnp.stack([st.position for st in states[1:]]).reshape(
        2, window, *built.state.position.shape
    )
    observed = observed + 1e-3  # a non-zero loss
    starts = [states[0], states[window]]
    batched = jpbf.simulate.rollout.stack(starts)
    lists = fit.allocate_windows(sim, params, starts, window * every)
    frame_loss = lambda x, y: losses.position_loss(x, y, built.state.static)  # noqa: E731
    value, final = jax.jit(fit.shooting_loss(sim, frame_loss, batched, lists, observed, every))(
        params
    )
    assert not bool(jnp.any(jpbf.physics.neighbors.overflowed(final)))
    expected = np.mean(
        [
            float(frame_loss(states[1 + w * window + f].position, observed[w, f]))
            for w in range(2)
            for f in range(window)
        ]
    )
    assert float(value) == pytest.approx(expected, rel=1e-9)


@pytest.mark.parametrize(
    "loss", ["occupancy", "height", pytest.param("front", marks=pytest.mark.slow)]
)
def test_jpbf_fit_with_each_correspondence_free_loss_moves_gravity_to_the_truth(
    tmp_path, capsys, loss
):
    # Gravity's y from −6 toward the target's −9.81, through `jpbf fit --loss LOSS` (the
    # target measured as that observation), a local fit alone: 4 L-BFGS-B iterations on the
    # whole horizon. (The front's is in `make test-slow`: the front is fitted from a file in
    # tests/test_observe.py.)
    import json

    from jpbf import cli

    scene_file, target = _target_run(tmp_path)
    out = tmp_path / "fit.json"
    argv = [
        "fit",
        str(target),
        "--scene",
        str(scene_file),
        "--params",
        "physics.gravity",
        "--set",
        "physics.gravity=[0,-6]",
        "--loss",
        loss,
        "--iterations",
        "4",
        "--design-points",
        "0",
        "--horizons",
        "1",
        "--out",
        str(out),
    ]
    assert cli.main(argv) == 0, capsys.readouterr().err
    document = json.loads(out.read_text())
    assert document["kind"] == loss
    assert document["loss_history"][-1] < 0.1 * document["loss_history"][0]
    g_y = document["values"]["physics.gravity"][1]
    assert abs(g_y + 9.81) < 0.25 * abs(-6.0 + 9.81), g_y


@pytest.mark.float32
def test_the_step_scene_front_fit_finds_the_truth_or_says_it_did_not(tmp_path):
    """A new user's fit: the column released against a step (c = 0.05, ε = 0.03 hidden,
    100 steps), observed with `jpbf observe --as front` and fitted with `jpbf fit` from
    ε = 0.01. A fit that says `success` has every value within three standard errors (and
    0.5 %) of the truth, and no continuation stage it took worsened the earlier horizon's fit
    beyond its noise; a stage that did is recorded as refused."""
    import json
    from pathlib import Path

    from jpbf import cli

    scene = Path(__file__).parent.parent / "experiments" / "scenes" / "column_step.toml"
    longer = ["--set", "steps=100", "--set", "output.save_every=5"]
    truth, front, out = tmp_path / "truth.h5", tmp_path / "front.csv", tmp_path / "fit.json"
    assert cli.main(["run", str(scene), "--out", str(truth), "--quiet", *longer]) == 0
    assert cli.main(["observe", str(truth), "--as", "front", "--out", str(front)]) == 0
    argv = ["fit", str(front), "--scene", str(scene), "--params"]
    argv += ["physics.viscosity,physics.vorticity", "--set", "physics.vorticity=0.01"]
    # The fit runs in a process of its own with XLA's default compiler options: it runs
    # hundreds of evaluations, which the test session's cheap-compile options slow 2× overall.
    env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}
    done = subprocess.run(
        [sys.executable, "-m", "jpbf.cli", *argv, *longer, "--out", str(out)],
        env=env,
        capture_output=True,
        text=True,
        timeout=900,
    )
    assert done.returncode == 0, done.stdout[-3000:] + done.stderr[-3000:]
    document = json.loads(out.read_text())
    hidden = {"physics.viscosity": 0.05, "physics.vorticity": 0.03}
    taken = [
        s
        for s in document["stages"]["continuation"]
        if s["steps"] <= document["stages"]["fitted_steps"]
    ]
    for stage in document["stages"]["continuation"]:
        earlier = stage.get("earlier_horizon")
        if earlier is not None and stage in taken:
            assert earlier["ok"], stage
    if document["success"]:
        for key, truth_value in hidden.items():
            value = document["values"][key]
            error = document["standard_errors"][key]["standard_error"]
            assert abs(value - truth_value) <= max(3 * error, 0.005 * truth_value), key
    else:
        assert document["reason"]


@pytest.mark.slow  # a float64 fit over up to 80 steps: about a minute on 2 cores
def test_the_dam_break_occupancy_fit_keeps_its_sharp_long_horizons(tmp_path):
    """Notebook 02 at full size: c and ε hidden at 0.05 in the 2D dam break, observed as
    occupancy with noise 0.002 and fitted from 3.3× too low. Its 60-step horizon's landscape
    is a sharp well at the hidden values (5× and 1.6× the centre's loss 10–20 % away), which
    a parabola does not follow: that stage and the 80-step one must be taken, not thrown away
    for a 30-step answer 8 % and 28 % off. A fit whose stages disagree does not claim success."""
    from jpbf.inverse import identify
    from jpbf.io import Trajectory

    hidden = {"physics.viscosity": 0.05, "physics.vorticity": 0.05}
    base = {"particles.spacing": 0.02, "steps": 80, "output.save_every": 10}
    run = tmp_path / "hidden.h5"
    jpbf.run(jpbf.load("dam_break_2d", base | hidden), run, precision="float64", progress=False)
    with Trajectory(run) as traj:
        clean = observe.measure(traj, "occupancy")
    path = observe.write(observe.with_noise(clean, 0.002, seed=1), tmp_path / "occupancy.h5")
    start = {k: 0.015 for k in hidden}
    scene = jpbf.load("dam_break_2d", base | start)
    ident, _ = identify.prepare(path, scene, list(hidden), precision="float64")
    result = identify.identify(ident)
    assert result.stages["fitted_steps"] == 80, result.stages["continuation"]
    for key in hidden:
        value = float(np.ravel(result.values[key.split(".")[1]])[0])
        assert abs(value / hidden[key] - 1) < 0.01, (key, value)
    assert not result.success or result.checks["stages_agree"]["ok"]


def test_a_fit_keeps_scorr_dq_below_one_whatever_bounds_it_is_given():
    """s_corr divides by W(Δq h), 0 at Δq = 1: a fit with no bounds, or bounds past 1, must
    still stop below it (the scene check refuses Δq ≥ 1 for the same reason)."""
    for bounds in (None, {"scorr_dq": (0.1, 2.0)}):
        ((low, high),) = fit.box_of(["scorr_dq"], [()], bounds)
        assert high == pytest.approx(np.log(0.999))
    ((low, high),) = fit.box_of(["scorr_dq"], [()], {"scorr_dq": (0.1, 0.5)})
    assert (low, high) == pytest.approx((np.log(0.1), np.log(0.5)))
    ((low, high),) = fit.box_of(["viscosity"], [()], None)  # other fields: as given
    assert low is None and high is None
    with pytest.raises(fit.SceneError, match="scorr_dq"):  # a box wholly past it: one line
        fit.box_of(["scorr_dq"], [()], {"scorr_dq": (1.2, 2.0)})
