"""Scene events (unlock, disable, enable) and gravity keyframes, inside one compiled scan."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import box_scene, tank_scene

import jpbf
from jpbf.physics import events as ev


def _tank_with_events(events, **extra):
    raw = tank_scene(2, spacing=0.02, depth=0.1, width=0.12, layers=2)
    raw["steps"] = 60
    raw["events"] = events
    raw.update(extra)
    return jpbf.validate(raw)


def test_scene_without_events_builds_what_it_built_before():
    built = jpbf.build(jpbf.load("dam_break_2d"))
    assert built.state.step is None and built.state.schedule is None
    assert built.params.gravity_times is None and built.params.gravity_values is None
    assert not built.config.events and not built.config.gravity_keys
    # The resolved scene (stored in trajectories, compared on resume) has no new keys.
    assert all(k not in jpbf.load("dam_break_2d").data for k in ("mesh", "events", "gravity_keys"))


def test_unlock_turns_a_static_group_into_fluid_within_one_compilation():
    scene = _tank_with_events([{"t": 0.1, "action": "unlock", "group": "floor"}])
    built = jpbf.build(scene)
    floor = built.groups["floor"]
    sim = jpbf.Simulator(built.config)
    ample = sim.allocate(built.state, capacity=60, cell_capacity=32)
    frames = list(sim.frames(built.params, built.state, scene.steps, 10, neighbors=ample))
    assert (
        sim._held_chunk._cache_size() == 1
    )  # one compiled chunk for the whole run, event included
    static = [f.state.static[floor].all() for f in frames]
    t = [f.time for f in frames]
    assert all(s for s, time in zip(static, t) if time < 0.1 - 1e-9)  # the floor is static before
    assert not any(f.state.static[floor].any() for f in frames if f.time > 0.1 + 1e-9)
    # Unlocked particles get the fluid's mass and move with the fluid. The floor lay on the
    # domain's boundary wall as a rest lattice, so as fluid it stays there, holding its height
    # under the water (it does not pack onto the wall plane).
    last = frames[-1].state
    fluid_mass = float(np.asarray(built.state.mass)[~np.asarray(built.state.static)][0])
    np.testing.assert_allclose(last.mass[floor], fluid_mass, rtol=1e-12)
    start = np.asarray(built.state.position)[floor]
    assert np.max(np.abs(last.position[floor] - start)) > 1e-4  # it moves: it is fluid now
    assert abs(np.mean(last.position[floor][:, 1]) - np.mean(start[:, 1])) < 0.25 * 0.02
    # The walls stayed where they were, bit for bit.
    walls = built.groups["left"] | built.groups["right"]
    np.testing.assert_array_equal(last.position[walls], np.asarray(built.state.position)[walls])


def test_disable_holds_a_group_out_of_the_physics_and_enable_brings_it_back():
    raw = box_scene(2, spacing=0.02)
    raw["fluid"] = [
        {"min": [0.0, 0.0], "max": [0.12, 0.12], "name": "a"},
        {"min": [0.3, 0.2], "max": [0.42, 0.32], "name": "b"},
    ]
    raw["steps"] = 40
    raw["events"] = [
        {"t": 0.0, "action": "disable", "group": "b"},
        {"t": 0.08, "action": "enable", "group": "b"},
    ]
    scene = jpbf.validate(raw)
    built = jpbf.build(scene)
    b = built.groups["b"]
    sim = jpbf.Simulator(built.config)
    frames = list(sim.frames(built.params, built.state, scene.steps, 5))
    start = np.asarray(built.state.position)[b]
    for f in frames:
        if f.time < 0.08 - 1e-9:  # disabled: held in place, massless, static
            np.testing.assert_array_equal(f.state.position[b], start)
            assert np.all(f.state.mass[b] == 0) and f.state.static[b].all()
    last = frames[-1].state
    assert not last.static[b].any() and np.all(last.mass[b] > 0)
    assert np.mean(last.position[b][:, 1]) < np.mean(start[:, 1]) - 0.01  # falling again


def test_events_name_real_groups():
    with pytest.raises(jpbf.SceneError, match="events\\[0\\].group 'flor' is no group"):
        jpbf.build(_tank_with_events([{"t": 0.1, "action": "unlock", "group": "flor"}]))
    with pytest.raises(jpbf.SceneError, match="events\\[0\\].action must be one of"):
        _tank_with_events([{"t": 0.1, "action": "melt", "group": "floor"}])
    with pytest.raises(jpbf.SceneError, match="gravity_keys\\[1\\].t"):
        jpbf.validate(
            {
                **box_scene(2),
                "gravity_keys": [{"t": 0.2, "value": [0, -9.81]}, {"t": 0.1, "value": [0, -9.81]}],
            }
        )


def test_gravity_turns_at_constant_rate_and_interpolates_magnitude():
    times = jnp.asarray([0.0, 1.0, 2.0])
    values = jnp.asarray([[0.0, -10.0], [10.0, 0.0], [0.0, 0.0]])
    interpolate = jax.jit(ev.interpolate_gravity)  # a compilation, not one per operation
    g = lambda t: np.asarray(interpolate(times, values, jnp.asarray(t)))  # noqa: E731
    np.testing.assert_allclose(g(-1.0), [0, -10], atol=1e-12)  # held before the first key
    half = g(0.5)  # a quarter turn, half done: 45°, magnitude kept
    np.testing.assert_allclose(np.linalg.norm(half), 10.0, rtol=1e-12)
    np.testing.assert_allclose(half, [10 * np.sin(np.pi / 4), -10 * np.cos(np.pi / 4)], rtol=1e-12)
    np.testing.assert_allclose(g(1.5), [5.0, 0.0], atol=1e-12)  # towards zero: linear
    np.testing.assert_allclose(g(3.0), [0.0, 0.0], atol=1e-12)  # held after the last
    # Parallel keys of different magnitude: linear in magnitude.
    np.testing.assert_allclose(
        interpolate(
            jnp.asarray([0.0, 1.0]), jnp.asarray([[0.0, -5.0], [0.0, -15.0]]), jnp.asarray(0.25)
        ),
        [0.0, -7.5],
        atol=1e-12,
    )


def _gravity_scene():
    raw = box_scene(2, spacing=0.04)
    raw["fluid"] = [{"min": [0.0, 0.0], "max": [0.16, 0.16]}]
    raw["steps"] = 12
    raw["gravity_keys"] = [
        {"t": 0.0, "value": [0.0, -9.81]},
        {"t": 0.03, "value": [3.0, -9.0]},
        {"t": 0.05, "value": [6.0, -6.0]},
    ]
    return jpbf.validate(raw)


def test_gravity_keyframes_reach_the_particles():
    scene = _gravity_scene()
    built = jpbf.build(scene, dtype="float64")
    assert built.config.gravity_keys and built.state.step is not None
    sim = jpbf.Simulator(built.config)
    final = list(sim.frames(built.params, built.state, scene.steps, 12))[-1].state
    # Gravity turned towards +x: the block drifts right; with constant gravity it does not.
    drift = np.mean(final.position[:, 0] - np.asarray(built.state.position)[:, 0])
    assert drift > 1e-3
    assert int(final.step) == scene.steps


def test_gradient_through_gravity_keyframes_matches_finite_differences():
    scene = _gravity_scene()
    built = jpbf.build(scene, dtype="float64")
    sim = jpbf.Simulator(built.config)
    neighbors = sim.allocate_for(built.params, built.state, steps=scene.steps)

    def loss(values):
        params = dataclasses.replace(built.params, gravity_values=values)
        final, nbrs = sim.rollout(params, built.state, neighbors, steps=scene.steps)
        return jnp.mean(final.position[:, 0]) + 0.5 * jnp.mean(final.position[:, 1]), nbrs

    values = built.params.gravity_values
    (value, nbrs), grad = jax.jit(jax.value_and_grad(loss, has_aux=True))(values)
    assert not bool(jpbf.physics.neighbors.overflowed(nbrs))
    grad = np.asarray(grad)
    assert np.abs(grad).max() > 1e-5
    f = jax.jit(lambda v: loss(v)[0])
    eps = 1e-4
    for k in range(values.shape[0]):
        for d in range(values.shape[1]):
            step = np.zeros(values.shape)
            step[k, d] = eps
            fd = (float(f(values + step)) - float(f(values - step))) / (2 * eps)
            np.testing.assert_allclose(grad[k, d], fd, rtol=2e-4, atol=1e-9)


def test_host_side_flags_follow_the_events():
    groups = {"a": np.array([True, True, False]), "b": np.array([False, False, True])}
    events = [
        {"t": 0.1, "action": "unlock", "group": "a"},
        {"t": 0.2, "action": "disable", "group": "b"},
    ]
    static = np.array([True, True, False])
    s, active = ev.static_at(static, groups, events, 0.05, 0.01)
    assert s.tolist() == [True, True, False] and active.all()
    s, active = ev.static_at(static, groups, events, 0.25, 0.01)
    assert s.tolist() == [False, False, False] and active.tolist() == [True, True, False]


@pytest.mark.parametrize("with_schedule", [True, False])
def test_unlocking_everything_now_lasts_and_gives_the_fluid_mass(with_schedule):
    # What the viewer's `g` does. With a schedule (an unlock of the floor at 0.1 s) the
    # schedule sets the flags every step: unlocking only the state's flags was undone at the
    # next step. The walls are unlocked too, by no event at all.
    events = [{"t": 0.1, "action": "unlock", "group": "floor"}] if with_schedule else []
    scene = _tank_with_events(events)
    built = jpbf.build(scene)
    sim = jpbf.Simulator(built.config)
    fluid_mass = float(built.params.rest_density) / built.config.lattice.kernel_sum
    was_static = np.asarray(built.state.static)
    state = ev.unlock_all(built.state, fluid_mass)
    assert (state.schedule is not None) == with_schedule
    ample = sim.allocate(state, capacity=60, cell_capacity=32)
    frames = list(sim.frames(built.params, state, 30, 10, neighbors=ample))
    assert all(not f.state.static.any() for f in frames)
    last = frames[-1].state
    np.testing.assert_allclose(last.mass[was_static], fluid_mass, rtol=1e-6)
    moved = np.linalg.norm(
        last.position[was_static] - np.asarray(built.state.position)[was_static], axis=1
    )
    assert moved.max() > 1e-3  # the walls fall as fluid


def test_a_stored_trajectory_replays_its_events_for_the_static_mask(tmp_path):
    scene = _tank_with_events([{"t": 0.1, "action": "unlock", "group": "floor"}])
    out = tmp_path / "unlock.h5"
    jpbf.run(scene, out, precision="float64", progress=False)
    built = jpbf.build(scene)
    floor = built.groups["floor"]
    with jpbf.Trajectory(out) as traj:
        before, _ = traj.static_at(0.05)
        after, active = traj.static_at(0.2)
    assert before[floor].all() and not after[floor].any() and active.all()
    np.testing.assert_array_equal(after[~floor], np.asarray(built.state.static)[~floor])
