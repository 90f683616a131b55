"""Static groups on a prescribed rigid motion (`[[motion]]`, `jpbf.physics.motion`): the motion
against SciPy's rotations, fluid carried by a moving tank, gradients with respect to the keys
against central differences, and one clear error for each bad motion."""

import dataclasses
import itertools
import tomllib

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.spatial.transform import Rotation, Slerp

import jpbf
from jpbf.physics import motion
from jpbf.scene import SceneError
from jpbf.scene.meshes import transform_matrix

# Under pytest-xdist the module's tests stay on one worker: building a scene with a motion
# evaluates the keys operation by operation (each compiled for its shapes), and the paddle
# scenes of equal shapes share those compilations.
pytestmark = pytest.mark.xdist_group("motion")


def _paddle_scene(keys, dim=2, steps=20, **extra):
    """A static paddle in a pool, moved by `keys`."""
    raw = {
        "dim": dim,
        "steps": steps,
        "domain": {"min": [0.0] * dim, "max": [0.6, 0.4] + [0.2] * (dim - 2)},
        "particles": {"spacing": 0.02},
        "fluid": [{"min": [0.0] * dim, "max": [0.6, 0.12] + [0.2] * (dim - 2)}],
        "static": [
            {
                "name": "paddle",
                "min": [0.2, 0.04] + [0.0] * (dim - 2),
                "max": [0.24, 0.2] + [0.2] * (dim - 2),
                "boundary": "particles",  # the paddle's particles are what is checked
            }
        ],
        "motion": [{"group": "paddle", "keys": keys, **extra}],
        "output": {"save_every": steps},
    }
    return jpbf.validate(raw)


def test_euler_keys_are_the_mesh_rotations():
    rng = np.random.default_rng(0)
    for angles in rng.uniform(-180, 180, (5, 3)):
        matrix = motion.quaternion_matrix(motion.euler_quaternion(jnp.asarray(angles)))
        np.testing.assert_allclose(matrix, transform_matrix(1.0, angles)[:3, :3], atol=1e-12)


def test_a_moving_group_follows_slerp_and_linear_translation_exactly():
    """3D: the paddle's particles at every saved step against SciPy's Slerp of the same
    Euler keys and np.interp of the translation, about the default pivot (the centroid)."""
    keys = [
        {"t": 0.0},
        {"t": 0.06, "rotation": [0.0, 0.0, 20.0], "translation": [0.01, 0.0, 0.0]},
        {"t": 0.12, "rotation": [10.0, -15.0, 5.0], "translation": [0.02, 0.01, 0.0]},
    ]
    scene = _paddle_scene(keys, dim=3, steps=30).with_overrides({"output.save_every": 3})
    built = jpbf.build(scene, dtype="float64")
    group = built.groups["paddle"]
    origin = np.asarray(built.state.motion_origin)[group]
    pivot = origin.mean(axis=0)
    times = [k["t"] for k in keys]
    slerp = Slerp(
        times,
        Rotation.from_euler("xyz", [k.get("rotation", [0, 0, 0]) for k in keys], degrees=True),
    )
    moves = np.array([k.get("translation", [0, 0, 0]) for k in keys])
    sim = jpbf.Simulator(built.config)
    dt = scene.dt
    for frame in sim.frames(built.params, built.state, scene.steps, 3):
        t = min(frame.step * dt, times[-1])
        move = np.array([np.interp(t, times, moves[:, d]) for d in range(3)])
        expected = pivot + move + slerp([t]).apply(origin - pivot)
        np.testing.assert_allclose(frame.state.position[group], expected, atol=1e-12)
        t0 = min((frame.step - 1) * dt, times[-1])
        before = pivot + np.array([np.interp(t0, times, moves[:, d]) for d in range(3)])
        before = before + slerp([t0]).apply(origin - pivot)
        np.testing.assert_allclose(frame.state.velocity[group], (expected - before) / dt, atol=1e-9)
    assert np.abs(frame.state.velocity[group]).max() == pytest.approx(0.0, abs=1e-12)  # held


def test_fluid_is_carried_along_by_a_moving_tank():
    """2D: a tank (floor and two walls, one group) accelerated to 0.4 m/s in 0.2 s, then
    steady: after 0.3 s more the fluid moves with it (mean velocity within 5 %), stays inside
    its walls, and never overflows its lists or turns non-finite."""
    spacing, speed = 0.01, 0.4
    raw = {
        "dim": 2,
        "duration": 0.5,
        "domain": {"min": [0.0, 0.0], "max": [0.8, 0.3], "walls": "projection"},
        "particles": {"spacing": spacing},
        "fluid": [{"min": [0.04, 0.04], "max": [0.2, 0.12]}],
        "static": [
            {"name": "tank", "min": [0.0, 0.0], "max": [0.24, 0.04], "boundary": "particles"},
            {"name": "tank", "min": [0.0, 0.04], "max": [0.04, 0.2], "boundary": "particles"},
            {"name": "tank", "min": [0.2, 0.04], "max": [0.24, 0.2], "boundary": "particles"},
        ],
        "motion": [
            {
                "group": "tank",
                "keys": [
                    {"t": 0.0},
                    {"t": 0.2, "translation": [0.5 * speed * 0.2, 0.0]},
                    {"t": 0.5, "translation": [0.5 * speed * 0.2 + speed * 0.3, 0.0]},
                ],
            }
        ],
        "solver": {"iterations": 6},
        "output": {"save_every": 25},
    }
    scene = jpbf.validate(raw)
    built = jpbf.build(scene, dtype="float64")
    # The ramp's translation is linear, so it starts at its mean speed: a jump to 0.2 m/s.
    fluid = ~np.asarray(built.state.static)
    tank = built.groups["tank"]
    for frame in jpbf.Simulator(built.config).frames(built.params, built.state, scene.steps, 25):
        assert np.isfinite(frame.state.position).all()
    x = frame.state.position
    walls = x[tank, 0]
    assert np.mean(frame.state.velocity[fluid, 0]) == pytest.approx(speed, rel=0.05)
    inner_left = walls.min() + 0.04
    inner_right = walls.max() - 0.04
    assert x[fluid, 0].min() > inner_left - 0.5 * spacing
    assert x[fluid, 0].max() < inner_right + 0.5 * spacing


def test_gradients_with_respect_to_the_keys_and_pivot_match_central_differences():
    """float64, 12 steps of a paddle turning and pushing: d(loss)/d(every key value, the
    pivot) against central differences, at two nearby key values."""
    keys = [{"t": 0.0}, {"t": 0.06, "rotation": [-25.0], "translation": [0.02, 0.0]}]
    scene = _paddle_scene(keys, steps=12)
    built = jpbf.build(scene, dtype="float64")
    sim = jpbf.Simulator(built.config)
    fluid = jnp.asarray(~np.asarray(built.state.static))
    neighbors = sim.allocate_for(built.params, built.state, steps=scene.steps)
    neighbors = sim.allocate(built.state, 2 * jpbf.physics.neighbors.capacity(neighbors))

    def loss(translation, rotation, pivot):
        params = dataclasses.replace(
            built.params,
            motion_translation=translation,
            motion_rotation=rotation,
            motion_pivot=pivot,
        )
        final, nbrs = sim.rollout(params, built.state, neighbors, steps=scene.steps)
        x = jnp.where(fluid[:, None], final.position, 0.0)
        return jnp.sum(x[:, 0] ** 2 + 0.3 * x[:, 1]) / jnp.sum(fluid), nbrs

    gradient = jax.jit(jax.value_and_grad(loss, argnums=(0, 1, 2), has_aux=True))
    value = jax.jit(lambda *a: loss(*a)[0])
    base = (
        built.params.motion_translation,
        built.params.motion_rotation,
        built.params.motion_pivot,
    )
    for shift in (0.0, 1.5):  # two nearby rotations of the last key
        args = (base[0], base[1].at[0, 1, 0].add(shift), base[2])
        (_, nbrs), grads = gradient(*args)
        assert not bool(jpbf.physics.neighbors.overflowed(nbrs))
        checked = [
            (0, (0, 1, 0), 1e-6),
            (0, (0, 1, 1), 1e-6),
            (1, (0, 1, 0), 1e-4),
            (2, (0, 0), 1e-6),
            (2, (0, 1), 1e-6),
        ]
        for which, index, eps in checked:
            plus = [a for a in args]
            minus = [a for a in args]
            plus[which] = args[which].at[index].add(eps)
            minus[which] = args[which].at[index].add(-eps)
            fd = (float(value(*plus)) - float(value(*minus))) / (2 * eps)
            g = float(grads[which][index])
            assert abs(fd) > 1e-6, (which, index)
            np.testing.assert_allclose(g, fd, rtol=1e-4, err_msg=f"{which} {index}")


def test_a_scene_without_motion_compiles_what_it_did():
    scene = jpbf.validate(tomllib.loads(_paddle_scene([{"t": 0.0}]).to_toml()))
    assert scene.data["motion"][0]["keys"][0]["rotation"] == [0.0]
    plain = dict(jpbf.scene.unresolved(scene.data))
    del plain["motion"]
    built = jpbf.build(jpbf.validate(plain))
    assert not built.config.motion and built.state.motion_group is None
    assert built.params.motion_times is None and built.state.step is None


@pytest.mark.parametrize(
    "change, message",
    [
        (dict(group="nothing"), "motion[0].group 'nothing' is no group of this scene"),
        (dict(group="fluid0"), "motion[0].group 'fluid0' is fluid"),
        (dict(keys=[{"t": 0.0}, {"t": 0.1, "translation": [0.0, 0.25]}]), "outside the domain"),
        (dict(keys=[{"t": 0.0}, {"t": 0.01, "translation": [0.1, 0.0]}]), "set solver.substeps"),
        (dict(keys=[{"t": 0.0, "rotation": [1.0, 2.0, 3.0]}]), "rotation must have 1 angle in 2D"),
        (dict(keys=[{"t": 0.1}, {"t": 0.1}]), "must be later than motion[0].keys[0].t"),
        (dict(keys=[]), "needs at least one key"),
    ],
)
def test_a_bad_motion_is_one_clear_error(change, message):
    entry = {"group": "paddle", "keys": [{"t": 0.0}], **change}
    raw = tomllib.loads(_paddle_scene([{"t": 0.0}]).to_toml())
    raw["motion"] = [entry]
    with pytest.raises(SceneError) as error:
        jpbf.build(jpbf.validate(raw))
    assert message in str(error.value) and "\n" not in str(error.value)


@pytest.mark.parametrize(
    "boundary, spacings, refused",
    [("particles", 0.3, False), ("particles", 0.5, True), ("implicit", 0.5, False)]
    + [("implicit", 1.0, False), ("implicit", 1.5, True)],
)
def test_a_motion_s_speed_limit_is_the_one_its_boundary_holds(boundary, spacings, refused):
    """A particle paddle may travel 0.3 spacings a step (faster, fluid tunnels through a
    shell), an implicit one a spacing (its trace holds up to 4, but the fluid it shoves piles
    up): the scene refuses what is faster, naming the substeps that would do."""
    raw = tomllib.loads(_paddle_scene([{"t": 0.0}]).to_toml())
    raw["static"][0]["boundary"] = boundary
    dt = raw["solver"]["dt"]
    step = spacings * raw["particles"]["spacing"]  # m a step
    raw["motion"][0]["keys"] = [{"t": 0.0}, {"t": 10 * dt, "translation": [10 * step, 0.0]}]
    scene = jpbf.validate(raw)
    if not refused:
        jpbf.build(scene)
        return
    with pytest.raises(SceneError) as error:
        jpbf.build(scene)
    limit = 0.3 if boundary == "particles" else 1.0
    needed = int(np.ceil(spacings / limit - 1e-9))
    assert f"at most {limit:g}" in str(error.value)
    assert f"set solver.substeps to {needed}" in str(error.value)


def test_the_sloshing_tank_sloshes_at_the_first_mode_of_linear_theory():
    """`sloshing_tank` (1 000 particles, shaken at f1 for two periods), s_corr off: after the
    shaking the surface at the left wall crosses its mean at the first mode's frequency of
    linear theory, f1 = √(g k tanh(k H))/2π with k = π/L, to within 6 % (measured −1.7 to
    +0.7 % over XLA's optimisation levels), counted while it sloshes (three or four periods
    here; then the highest particle's jitter crosses the mean at random).
    s_corr's artificial pressure stiffens the free surface as surface tension would, which
    linear gravity-wave theory leaves out: with the scene's k the fitted frequency is +5 % at
    this 1 cm spacing and +3 % at 5 mm (experiments/sloshing.py)."""
    scene = jpbf.load("sloshing_tank", {"output.save_every": 2, "physics.scorr_k": 0.0})
    fluid_box = scene.data["fluid"][0]
    left = fluid_box["min"][0]
    length = fluid_box["max"][0] - left
    depth = fluid_box["max"][1] - fluid_box["min"][1]
    k = np.pi / length
    f1 = np.sqrt(9.81 * k * np.tanh(k * depth)) / (2 * np.pi)
    built = jpbf.build(scene)
    tank, fluid = built.groups["tank"], ~np.asarray(built.state.static)
    start = np.asarray(built.state.position)[tank, 0].mean()
    spacing = scene.data["particles"]["spacing"]
    times, eta = [], []
    for frame in jpbf.Simulator(built.config).frames(built.params, built.state, scene.steps, 2):
        x = frame.state.position
        px = x[fluid, 0] - (x[tank, 0].mean() - start)
        times.append(frame.time)
        eta.append(x[fluid, 1][px < left + 2 * spacing].max())
    times, eta = np.array(times), np.array(eta)
    free = times > scene.data["motion"][0]["keys"][-1]["t"] + 0.2
    t, e = times[free], eta[free] - eta[free].mean()
    # The highest particle jitters by a fraction of a spacing: smooth over 0.1 s (an eighth
    # of a period) so that the jitter adds no crossings of the mean.
    window = int(round(0.1 / (t[1] - t[0]))) | 1
    e = np.convolve(e, np.ones(window) / window, mode="same")
    t, e = t[window:-window], e[window:-window]
    up = np.flatnonzero((e[:-1] < 0) & (e[1:] >= 0))  # upward mean crossings
    crossings = t[up] - e[up] * (t[up + 1] - t[up]) / (e[up + 1] - e[up])

    def sloshing(at):  # the surface still moves by half a spacing in the period after `at`
        return np.ptp(e[(t >= at) & (t < at + 1 / f1)]) > spacing / 2

    # Once the slosh has died down to the highest particle's jitter, the mean crossings are
    # noise: count those of the slosh only.
    crossings = np.array(list(itertools.takewhile(sloshing, crossings)))
    assert len(crossings) >= 3
    frequency = (len(crossings) - 1) / (crossings[-1] - crossings[0])
    assert frequency == pytest.approx(f1, rel=0.06)
    assert np.ptp(e) > 2 * spacing  # it sloshes: the surface moves by more than two spacings


def _moving_tank_raw():
    return {
        "dim": 2,
        "duration": 0.6,
        "domain": {"min": [0.0, 0.0], "max": [0.8, 0.3]},
        "particles": {"spacing": 0.01},
        "fluid": [{"min": [0.04, 0.04], "max": [0.2, 0.16]}],
        "static": [
            {"name": "tank", "min": [0.02, 0.02], "max": [0.22, 0.04], "boundary": "particles"},
            {"name": "tank", "min": [0.02, 0.04], "max": [0.04, 0.2], "boundary": "particles"},
            {"name": "tank", "min": [0.2, 0.04], "max": [0.22, 0.2], "boundary": "particles"},
            # Five cells square: its inner cells are enclosed static cells of the leak map.
            {"name": "stirrer", "min": [0.1, 0.07], "max": [0.15, 0.12], "boundary": "particles"},
        ],
        "motion": [
            {"group": "tank", "keys": [{"t": 0.0}, {"t": 0.6, "translation": [0.12, 0.0]}]},
            {
                "group": "stirrer",
                "pivot": [0.125, 0.095],
                "keys": [
                    {"t": 0.0},
                    {"t": 0.3, "rotation": [20.0]},
                    {"t": 0.6, "rotation": [-20.0], "translation": [0.12, 0.0]},
                ],
            },
        ],
        "output": {"save_every": 10},
    }


def test_several_groups_move_each_by_its_own_keys(tmp_path):
    """Two groups with two and three keys (the shorter padded): each follows its own motion
    (against NumPy), and `jpbf run` counts no leak where the stirrer was before it moved
    (the leak map leaves moving groups out)."""
    scene = jpbf.validate(_moving_tank_raw())
    built = jpbf.build(scene, dtype="float64")
    origin = np.asarray(built.state.motion_origin)
    summary = jpbf.run(scene, tmp_path / "tank.h5", precision="float64", progress=False)
    assert not [w for w in summary.warnings if "leaked" in w]
    with jpbf.io.Trajectory(tmp_path / "tank.h5") as t:
        last = t.frame(t.n_frames - 1)
        assert int(np.max(t.series("leaks"))) == 0
    tank, stirrer = built.groups["tank"], built.groups["stirrer"]
    np.testing.assert_allclose(last["position"][tank], origin[tank] + [0.12, 0.0], atol=1e-12)
    angle = np.radians(-20.0)
    turn = np.array([[np.cos(angle), -np.sin(angle)], [np.sin(angle), np.cos(angle)]])
    pivot = np.array([0.125, 0.095])
    expected = pivot + [0.12, 0.0] + (origin[stirrer] - pivot) @ turn.T
    np.testing.assert_allclose(last["position"][stirrer], expected, atol=1e-12)


@pytest.mark.float32
def test_equal_keys_hold_in_float32():
    """Two keys with the same rotation (a pure translation, a hold, the padding of a shorter
    key list) give that rotation exactly, also in float32, where their dot product rounds to
    1 (an arccos slerp would divide 0 by 0), and a finite gradient."""
    for angles in ([0.0, 0.0, 0.0], [0.0, 0.0, 45.0], [12.0, -40.0, 170.0]):
        q = motion.euler_quaternion(jnp.asarray(angles, jnp.float32))
        for s in (0.0, 0.3, 1.0):
            np.testing.assert_allclose(motion.slerp(q, q, jnp.float32(s)), q, atol=1e-6)
        grad = jax.grad(lambda a: jnp.sum(motion.slerp(q, motion.euler_quaternion(a), 0.3)))(
            jnp.asarray(angles, jnp.float32)
        )
        assert np.all(np.isfinite(grad))
    keys = [
        {"t": 0.0},
        {"t": 0.06, "translation": [0.01, 0.0, 0.0]},
        {"t": 0.09, "translation": [0.01, 0.0, 0.0], "rotation": [0.0, 0.0, 10.0]},
        {"t": 0.12, "translation": [0.01, 0.0, 0.0], "rotation": [0.0, 0.0, 10.0]},
    ]
    built = jpbf.build(_paddle_scene(keys, dim=3, steps=30), dtype="float32")
    group = built.groups["paddle"]
    sim = jpbf.Simulator(built.config)
    for frame in sim.frames(built.params, built.state, 30, 10):
        assert np.isfinite(frame.state.position).all()
    x0 = np.asarray(built.state.position, float)[group]
    first = np.asarray(next(iter(sim.frames(built.params, built.state, 10, 10))).state.position)
    np.testing.assert_allclose(first[group], x0 + [10 * 0.005 / 0.06 * 0.01, 0, 0], atol=2e-6)
