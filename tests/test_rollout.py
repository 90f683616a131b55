import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import box_scene, tank_scene

import jpbf
from jpbf.physics import neighbors as nbr
from jpbf.physics.state import PARAM_DEFAULTS


def test_water_at_rest_settles(settled_tank2d):
    built, frames = settled_tank2d
    config = built.config
    fluid = ~np.asarray(built.state.static)
    speeds = [np.linalg.norm(f.state.velocity[fluid], axis=1) for f in frames]
    # Velocities die down: after 2 s the settling wave has decayed (measured at dt 0.004, where
    # XSPH smooths 0.8× as much per step as at 0.005: mean 0.014–0.017, max 0.045 m/s, against
    # 0.08 m/s mean in the first 0.1 s).
    assert np.mean(speeds[-1]) < 0.025 and np.max(speeds[-1]) < 0.1
    assert np.mean(speeds[-1]) < 0.25 * np.mean(speeds[0])
    # Low compression (4 iterations, 20 particles deep).
    assert frames[-1].density_error_mean < 0.03
    # No particle lost or outside the box, none inside the walls.
    x = frames[-1].state.position
    assert x.shape == np.asarray(built.state.position).shape
    assert np.all(np.isfinite(x))
    assert np.all(x >= np.asarray(config.domain_min)) and np.all(x <= np.asarray(config.domain_max))
    t = 3 * config.spacing
    inner = x[fluid]
    assert inner[:, 1].min() > t - 0.5 * config.spacing
    assert inner[:, 0].min() > t - 0.5 * config.spacing
    # The free surface stays near the filled height (0.2 m above the floor).
    top = np.sort(inner[:, 1])[-10:].mean() - t
    assert top == pytest.approx(0.2, abs=0.02)


def test_static_particles_never_move(settled_tank2d):
    built, frames = settled_tank2d
    static = np.asarray(built.state.static)
    start = np.asarray(built.state.position)[static]
    for frame in frames:
        assert np.array_equal(frame.state.position[static], start)  # bit-exact
        assert not np.any(frame.state.velocity[static])


def test_fluid_neither_sinks_into_nor_floats_above_static_floor(settled_tank2d):
    built, frames = settled_tank2d
    s = built.config.spacing
    x = frames[-1].state.position[~np.asarray(built.state.static)]
    columns = int(round(0.2 / s))
    lowest = np.sort(x[:, 1])[:columns].mean()
    top_static = 3 * s - s / 2
    assert (lowest - top_static) / s == pytest.approx(1.0, abs=0.15)
    # No density hole at the wall: fluid next to static particles is as dense as the interior
    # (interior: away from the walls and at least one kernel radius below the free surface).
    from scipy.spatial import cKDTree

    h = built.config.kernel_radius
    rho = frames[-1].density[~np.asarray(built.state.static)] / 1000.0
    walls = frames[-1].state.position[np.asarray(built.state.static)]
    submerged = x[:, 1] < np.sort(x[:, 1])[-columns:].mean() - h
    near = (cKDTree(walls).query(x)[0] < h) & submerged
    interior = ~near & submerged
    assert near.sum() > 20 and interior.sum() > 20
    assert rho[near].mean() == pytest.approx(rho[interior].mean(), abs=0.01)


@pytest.fixture(scope="module")
def drop2d():
    scene = jpbf.validate(
        box_scene(2, fluid=None)
        | {
            "fluid": [
                {"min": [0.0, 0.0], "max": [0.6, 0.08]},
                {"min": [0.25, 0.2], "max": [0.35, 0.3]},
            ],
        }
    )
    return scene, jpbf.build(scene, dtype="float64")


def test_density_error_falls_as_iterations_grow(drop2d):
    scene, built = drop2d
    errors = []
    for iterations in (1, 3, 9):
        config = dataclasses.replace(built.config, iterations=iterations)
        sim = jpbf.Simulator(config)
        frames = list(sim.frames(built.params, built.state, 40, 40))
        errors.append(frames[-1].density_error_mean)
    assert errors[0] > errors[1] > errors[2]
    assert errors[2] < 0.5 * errors[0]


def test_overflow_is_detected_and_repaired(drop2d):
    scene, built = drop2d
    sim = jpbf.simulator_for(built.config)
    ample = list(sim.frames(built.params, built.state, 40, 10))
    tiny = sim.allocate(built.state, capacity=3, cell_capacity=4)
    repaired = list(sim.frames(built.params, built.state, 40, 10, neighbors=tiny))
    assert sum(f.reallocations for f in repaired) >= 1
    assert repaired[-1].neighbor_capacity > 3
    np.testing.assert_allclose(repaired[-1].state.position, ample[-1].state.position, atol=1e-12)


def test_overflow_is_never_silent_in_the_pure_rollout(drop2d):
    scene, built = drop2d
    sim = jpbf.simulator_for(built.config)
    tiny = sim.allocate(built.state, capacity=3, cell_capacity=4)
    _, neighbors = jax.jit(sim.rollout, static_argnames="steps")(
        built.params, built.state, tiny, steps=5
    )
    assert bool(nbr.overflowed(neighbors))


def test_nan_is_reported_with_its_step(drop2d, tmp_path):
    scene, built = drop2d
    sim = jpbf.simulator_for(built.config)
    good = list(sim.frames(built.params, built.state, 30, 10))[-1]
    poisoned = dataclasses.replace(good.state, velocity=good.state.velocity.copy())
    poisoned.velocity[5, 0] = np.nan  # position becomes NaN on the next step
    state = jax.tree_util.tree_map(jnp.asarray, poisoned)
    with pytest.raises(jpbf.NonFiniteError, match="at step 31") as info:
        list(sim.frames(built.params, state, 60, 10, start_step=30))
    assert info.value.step == 31


def test_nan_run_keeps_every_frame_before_it(tmp_path, monkeypatch):
    # Fault injection: the velocities turn NaN after step 20 of the run.
    scene = jpbf.validate(box_scene(2))
    built = jpbf.build(scene, dtype="float64")
    sim = jpbf.Simulator(built.config)
    chunk = sim._held_chunk

    def faulty(params, state, neighbors, first_step, count, steps):
        if int(first_step) >= 20:
            state = dataclasses.replace(state, velocity=state.velocity.at[3, 1].set(jnp.nan))
        return chunk(params, state, neighbors, first_step, count, steps=steps)

    sim._held_chunk = faulty
    monkeypatch.setattr(jpbf.simulate.runner, "simulator_for", lambda config: sim)
    out = tmp_path / "nan.h5"
    with pytest.raises(jpbf.NonFiniteError, match="at step 21"):
        jpbf.run(scene, out, precision="float64", progress=False)
    data = jpbf.read(out)
    assert data["attrs"]["complete"] == False  # noqa: E712
    assert "step 21" in data["attrs"]["error"]
    assert list(data["step"]) == [0, 10, 20]
    assert np.all(np.isfinite(data["position"]))


def test_float32_and_float64_agree(tank2d):
    scene, built64 = tank2d
    built32 = jpbf.build(scene, dtype="float32")
    finals = []
    for built in (built32, built64):
        sim = jpbf.Simulator(built.config)
        frames = list(sim.frames(built.params, built.state, 50, 50))
        finals.append(frames[-1])
    assert finals[0].state.position.dtype == np.float32
    assert finals[1].state.position.dtype == np.float64
    # 50 steps of a settling tank: the trajectories agree to well under a particle spacing.
    diff = np.abs(finals[0].state.position - finals[1].state.position)
    assert np.max(diff) < 0.05 * built64.config.spacing
    assert finals[0].density_error_mean == pytest.approx(finals[1].density_error_mean, abs=2e-3)


def test_chunks_and_new_parameter_values_do_not_recompile(drop2d):
    scene, built = drop2d
    sim = jpbf.Simulator(built.config)
    ample = sim.allocate(
        built.state, capacity=40, cell_capacity=24
    )  # no re-allocation (that would recompile)
    frames = list(sim.frames(built.params, built.state, 20, 10, neighbors=ample))
    assert sum(f.reallocations for f in frames) == 0
    assert sim._held_chunk._cache_size() == 1
    # New values, and a last chunk shorter than the others (25 = 10 + 10 + 5): one program.
    for viscosity, relaxation in ((0.02, 0.2), (0.05, 0.05)):
        params = built.params.replace(viscosity=viscosity, relaxation=relaxation)
        frames = list(sim.frames(params, built.state, 25, 10, neighbors=ample))
        assert sum(f.reallocations for f in frames) == 0
        assert [f.step for f in frames] == [10, 20, 25]
    assert sim._held_chunk._cache_size() == 1


def test_grad_of_a_rollout_loss_is_finite_and_nonzero(drop2d):
    scene, built = drop2d
    sim = jpbf.simulator_for(built.config)
    neighbors = sim.allocate_for(built.params, built.state, 8)  # lists that hold the whole run

    def mean_height(params):
        final, lists = sim.rollout(params, built.state, neighbors, steps=8)
        fluid = ~built.state.static
        return jnp.sum(jnp.where(fluid, final.position[:, 1], 0.0)) / jnp.sum(fluid), lists

    grads, lists = jax.jit(jax.grad(mean_height, has_aux=True))(built.params)
    assert not bool(nbr.overflowed(lists))  # AD and the differences below see full lists

    def loss(params):
        return mean_height(params)[0]

    leaves = {
        k: np.asarray(getattr(grads, k))
        for k in ("dt", "gravity", "relaxation", "scorr_k", "viscosity")
    }
    for name, value in leaves.items():
        assert np.all(np.isfinite(value)), name
    assert leaves["gravity"][1] > 0  # stronger (less negative) gravity raises the mean height
    # A finite-difference check of one component, in float64.
    eps = 1e-4
    up = loss(built.params.replace(gravity=built.params.gravity + jnp.asarray([0.0, eps])))
    down = loss(built.params.replace(gravity=built.params.gravity - jnp.asarray([0.0, eps])))
    assert leaves["gravity"][1] == pytest.approx(float(up - down) / (2 * eps), rel=1e-4)


def test_grad_in_3d_with_every_term_on_is_finite_for_every_parameter():
    raw = box_scene(3, spacing=0.025)
    raw["physics"] = {"vorticity": 0.05, "viscosity": 0.02}
    built = jpbf.build(jpbf.validate(raw), dtype="float64")
    assert built.config.vorticity and built.config.xsph and built.config.scorr
    sim = jpbf.simulator_for(built.config)
    steps = 6
    neighbors = sim.allocate_for(built.params, built.state, steps)

    def loss(params, position):
        state = dataclasses.replace(built.state, position=position)
        final, nbrs = sim.rollout(params, state, neighbors, steps=steps)
        return jnp.mean(final.position[:, 1]) + 0.1 * jnp.mean(final.velocity**2), nbrs

    (value, nbrs), (g_params, g_position) = jax.jit(
        jax.value_and_grad(loss, argnums=(0, 1), has_aux=True)
    )(built.params, built.state.position)
    assert not bool(nbr.overflowed(nbrs))
    for name in ("gravity", *PARAM_DEFAULTS):  # every Params field of a scene without keys
        assert np.all(np.isfinite(np.asarray(getattr(g_params, name)))), name
    assert np.all(np.isfinite(np.asarray(g_position)))
    assert float(jnp.abs(g_params.vorticity)) > 0 and float(jnp.abs(g_params.viscosity)) > 0


@pytest.mark.float32
def test_small_3d_tank_keeps_its_walls_and_its_water():
    raw = tank_scene(3, spacing=0.025, depth=0.1, width=0.1)
    built = jpbf.build(jpbf.validate(raw))  # float32, the default precision
    sim = jpbf.simulator_for(built.config)
    frames = list(sim.frames(built.params, built.state, 150, 50))
    static = np.asarray(built.state.static)
    x = frames[-1].state.position
    assert np.array_equal(x[static], np.asarray(built.state.position)[static])
    t = 3 * 0.025
    fluid = x[~static]
    assert np.all(np.isfinite(fluid))
    assert fluid[:, 1].min() > t - 0.5 * 0.025 and fluid[:, 0].min() > t - 0.5 * 0.025
    assert fluid[:, 2].min() > t - 0.5 * 0.025 and fluid[:, 0].max() < t + 0.1 + 0.5 * 0.025
    assert frames[-1].density_error_mean < 0.03


@pytest.mark.slow
def test_builtin_3d_hydrostatic_tank_settles():
    scene = jpbf.load("hydrostatic")
    built = jpbf.build(scene)
    sim = jpbf.simulator_for(built.config)
    frames = list(sim.frames(built.params, built.state, scene.steps, 50))
    static = np.asarray(built.state.static)
    last = frames[-1]
    assert np.array_equal(last.state.position[static], np.asarray(built.state.position)[static])
    fluid = last.state.position[~static]
    s, t = 0.02, 0.06
    assert np.all(np.isfinite(fluid))
    assert np.all(fluid[:, [0, 1, 2]].min(axis=0) > t - 0.5 * s)
    assert fluid[:, 0].max() < 0.34 + 0.5 * s and fluid[:, 2].max() < 0.34 + 0.5 * s
    assert last.density_error_mean < 0.03
    speeds = np.linalg.norm(last.state.velocity[~static], axis=1)
    assert np.mean(speeds) < np.mean(np.linalg.norm(frames[0].state.velocity[~static], axis=1))


def _faulty_simulator(scene, monkeypatch, after_step=20):
    """A simulator whose velocities turn NaN after `after_step`, used by
    `jpbf.simulate.runner.run`."""
    built = jpbf.build(scene, dtype="float32")
    sim = jpbf.Simulator(built.config)
    chunk = sim._held_chunk

    def faulty(params, state, neighbors, first_step, count, steps):
        if int(first_step) >= after_step:
            state = dataclasses.replace(state, velocity=state.velocity.at[3, 1].set(jnp.nan))
        return chunk(params, state, neighbors, first_step, count, steps=steps)

    sim._held_chunk = faulty
    monkeypatch.setattr(jpbf.simulate.runner, "simulator_for", lambda config: sim)


def test_cli_exit_status_1_on_a_nan_and_the_frames_before_it_kept(tmp_path, monkeypatch, capsys):
    from jpbf import cli

    raw = box_scene(2)
    raw["steps"], raw["output"] = 40, {"save_every": 10}
    path = tmp_path / "box.toml"
    path.write_text(jpbf.scene.dump_toml(raw))
    _faulty_simulator(jpbf.validate(raw), monkeypatch)
    out = tmp_path / "nan.h5"
    assert cli.main(["run", str(path), "--out", str(out), "--quiet"]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert (
        len(err) == 1 and "non-finite" in err[0].lower() and "frames before it are kept" in err[0]
    ), err
    assert list(jpbf.read(out)["step"]) == [0, 10, 20]


def test_cli_exit_status_1_when_the_disk_fills_mid_run(tmp_path, monkeypatch, capsys):
    # An OSError while writing frames is a failed run (1), not bad input (2); frames kept.
    from jpbf import cli, io

    raw = box_scene(2)
    raw["steps"], raw["output"] = 40, {"save_every": 10}
    path = tmp_path / "box.toml"
    path.write_text(jpbf.scene.dump_toml(raw))
    append = io.TrajectoryWriter.append

    def full_disk(self, frame):
        if frame.step >= 20:
            raise OSError(28, "No space left on device")
        return append(self, frame)

    monkeypatch.setattr(io.TrajectoryWriter, "append", full_disk)
    out = tmp_path / "full.h5"
    assert cli.main(["run", str(path), "--out", str(out), "--quiet"]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "No space left on device" in err[0] and "frame 20" in err[0], err
    data = jpbf.read(out)
    assert list(data["step"]) == [0, 10] and data["attrs"]["complete"] == False  # noqa: E712


@pytest.mark.float32
def test_lists_that_cannot_be_repaired_raise_neighbor_overflow_error():
    raw = box_scene(2)
    raw["physics"] = {"gravity": [0.0, -3000.0]}  # packs the fluid far denser than at rest
    built = jpbf.build(jpbf.validate(raw), dtype="float32")
    sim = jpbf.Simulator(built.config, max_reallocations=0)
    with pytest.raises(jpbf.NeighborOverflowError, match="after 0 re-allocations at step") as info:
        list(sim.frames(built.params, built.state, 20, 10))
    assert int(str(info.value).split("at step ")[1].split()[0]) < 20
    tiny = sim.allocate(built.state, capacity=2, cell_capacity=2)
    with pytest.raises(jpbf.NeighborOverflowError, match="initial state"):
        sim.frame_of(built.params, built.state, tiny, 0)


def test_run_with_duration_and_preset_runs_what_they_say(tmp_path):
    from jpbf import cli
    from jpbf.scene import presets

    out = tmp_path / "p.h5"
    argv = [
        "run",
        "dam_break_2d",
        "--preset",
        "fast",
        "--duration",
        "0.02",
        "--set",
        "particles.spacing=0.02",
        "--out",
        str(out),
        "--quiet",
    ]
    assert cli.main(argv) == 0
    data = jpbf.read(out)
    keys = presets.preset_overrides("fast")
    stored = jpbf.validate(jpbf.scene.parse(data["attrs"]["scene"])).data
    assert stored["solver"]["iterations"] == keys["solver.iterations"]
    assert float(data["attrs"]["dt"]) == keys["solver.dt"]
    assert data["time"][-1] == pytest.approx(0.02)  # the duration, at the preset's dt
    assert data["step"][-1] == round(0.02 / keys["solver.dt"])


def test_frame_times_are_the_scene_s_steps_times_its_dt():
    """dt = 0.004 s is a float32 in Params; frame 750 is at 3.0 s, as the scene says, not at
    750 times the float32 (3.000000142 s)."""
    from jpbf.simulate.rollout import frame_time

    dt = np.float32(0.004)
    assert float(dt) * 750 != 3.0  # what the float32 alone gives
    assert frame_time(750, dt) == 3.0
    assert frame_time(25, jnp.asarray(0.004, jnp.float32)) == 0.1
    assert frame_time(3, np.float64(1.0 / 3.0)) == pytest.approx(1.0, abs=1e-12)
