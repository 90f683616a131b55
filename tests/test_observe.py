"""Observation files and operators against independent references, and `jpbf fit` from them."""

import json
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import box_scene

from jpbf import cli
from jpbf.errors import ObservationError
from jpbf.inverse import observe
from jpbf.scene import dump_toml, lattice_box

S = 0.02  # lattice spacing of the operator tests
# The operators jitted (the spacing and the pixels static): a compilation each, not one for
# each of their operations.
_occupancy = jax.jit(observe.occupancy, static_argnums=(2, 3, 4, 5, 6))
_height = jax.jit(observe.height, static_argnums=(2, 4, 5))
_front = jax.jit(observe.front, static_argnums=2)


def _cells_over_pixels(x, spacing, pixel, shape, fine=2000):
    """Brute force: each particle's cell (side s) against each pixel by a fine midpoint
    rule, summed over the particles: [ny, nx]."""
    u = (np.arange(fine) + 0.5) / fine * pixel
    want = np.zeros(shape)
    for p in x:
        inside_x = np.abs(np.arange(shape[1])[:, None] * pixel + u - p[0]) < spacing / 2
        inside_y = np.abs(np.arange(shape[0])[:, None] * pixel + u - p[1]) < spacing / 2
        want += np.outer(inside_y.mean(axis=1), inside_x.mean(axis=1))
    return want


def test_occupancy_is_the_cells_volume_in_each_pixel():
    rng = np.random.default_rng(0)
    x = rng.uniform(0.05, 0.25, (30, 2))
    fluid = np.ones(30, bool)
    fluid[:4] = False
    origin, pixel, shape = (0.0, 0.0), 0.03, (10, 10)
    got = np.asarray(_occupancy(jnp.asarray(x), jnp.asarray(fluid), S, origin, pixel, shape))
    want = _cells_over_pixels(x[fluid], S, pixel, shape)
    np.testing.assert_allclose(got, np.minimum(want, 1.0), atol=1e-3)
    # Through a blur: the cells rasterised finely, blurred by a sampled Gaussian, then
    # averaged over each pixel.
    from scipy import ndimage

    fine = 150
    cell = pixel / fine
    grid = (np.arange(shape[0] * fine) + 0.5) * cell, (np.arange(shape[1] * fine) + 0.5) * cell
    image = np.zeros((len(grid[0]), len(grid[1])))
    for p in x[fluid]:
        image += np.outer(np.abs(grid[1] - p[1]) < S / 2, np.abs(grid[0] - p[0]) < S / 2)
    psf = 0.012
    blurred = ndimage.gaussian_filter(image, psf / cell, mode="constant", truncate=6.0)
    want = blurred.reshape(shape[0], fine, shape[1], fine).mean(axis=(1, 3))
    got = _occupancy(jnp.asarray(x), jnp.asarray(fluid), S, origin, pixel, shape, psf)
    np.testing.assert_allclose(np.asarray(got), np.minimum(want, 1.0), atol=3e-3)
    # Inside a lattice block a pixel is covered exactly once.
    block = lattice_box([0.0, 0.0], [0.2, 0.2], S)
    cover = _occupancy(jnp.asarray(block), jnp.ones(len(block), bool), S, origin, 0.04, (5, 5))
    np.testing.assert_allclose(np.asarray(cover)[:5, :5], 1.0, atol=1e-5)


def test_height_is_the_depth_of_a_lattice_column_and_the_front_its_edge():
    block = jnp.asarray(lattice_box([0.0, 0.0], [0.3, 0.16], S))
    fluid = jnp.ones(len(block), bool)
    columns = jnp.asarray([[0.05], [0.15], [0.25], [0.5]])
    width = 0.03
    depth = np.asarray(_height(block, fluid, S, columns, 1, width))
    np.testing.assert_allclose(depth[:3], 0.16, rtol=1e-5)
    assert depth[3] < 1e-12  # dry
    # A drop far ahead counts by its volume (s² over the column's width), not its height.
    drop = jnp.concatenate([block, jnp.asarray([[0.5, 0.3]])])
    wet = np.asarray(_height(drop, jnp.ones(len(drop), bool), S, columns, 1, width))
    assert wet[3] == pytest.approx(S**2 / width, rel=1e-5)
    # A flat face: the column behind weighs e⁻⁴, so the soft edge is 2 % of s short.
    assert float(_front(block, fluid, S)) == pytest.approx(0.3 - 0.0187 * S, abs=1e-4 * S)
    # Static particles are not fluid: they move neither the front nor the depth.
    fluid = fluid.at[-1].set(False)
    assert float(_front(block, fluid, S)) == pytest.approx(0.3 - 0.0187 * S, abs=0.01 * S)
    moved = jax.jit(jax.grad(lambda p: observe.front(p, fluid, S)))(block)
    assert np.all(np.isfinite(np.asarray(moved))) and float(moved[:, 0].sum()) == pytest.approx(1)


def _scene_file(tmp_path, physics=None, steps=30):
    raw = box_scene(2, spacing=S)
    raw["fluid"] = [{"min": [0.0, 0.0], "max": [0.12, 0.16]}]
    raw["steps"], raw["output"] = steps, {"save_every": 5}
    if physics:
        raw["physics"] = physics
    path = tmp_path / "scene.toml"
    path.write_text(dump_toml(raw))
    return path


@pytest.fixture(scope="module")
def target(tmp_path_factory):
    """A float64 run of a small column with XSPH c = 0.08 (the hidden value)."""
    root = tmp_path_factory.mktemp("observe")
    scene = _scene_file(root, {"viscosity": 0.08})
    run = root / "target.h5"
    argv = ["run", str(scene), "--out", str(run), "--precision", "float64", "--quiet"]
    assert cli.main(argv) == 0
    return root, scene, run


@pytest.mark.parametrize("kind, suffix", [("front", "csv"), ("height", "csv"), ("occupancy", "h5")])
def test_observe_writes_each_kind_and_read_gets_it_back(target, tmp_path, kind, suffix):
    from jpbf.io import Trajectory

    root, _, run = target
    out = tmp_path / f"obs.{suffix}"
    assert cli.main(["observe", str(run), "--as", kind, "--out", str(out)]) == 0
    assert observe.file_kind(out) == kind
    obs = observe.read(out)
    with Trajectory(run) as traj:
        direct = observe.measure(traj, kind)
        np.testing.assert_allclose(obs.time, traj.series("time"))
    np.testing.assert_allclose(obs.values, direct.values, rtol=1e-6, atol=1e-7)
    if kind == "front":
        assert out.read_text().splitlines()[0] == "time,front"
    if kind == "height":
        assert out.read_text().splitlines()[0] == "time,x,height"
    # Noise: Gaussian draws of the given standard deviation (seed 0), where not clipped.
    noisy = tmp_path / f"noisy.{suffix}"
    argv = ["observe", str(run), "--as", kind, "--noise", "0.01", "--out", str(noisy)]
    assert cli.main(argv) == 0
    draws = np.random.default_rng(0).normal(0.0, 0.01, direct.values.shape)
    kept = (direct.values + draws > 0) & (direct.values + draws < (1 if kind == "occupancy" else 9))
    np.testing.assert_allclose(
        (observe.read(noisy).values - direct.values)[kept], draws[kept], atol=1e-6
    )
    if kind == "occupancy":
        assert observe.read(noisy).noise == 0.01


EXPERIMENTS = Path(__file__).parent.parent / "experiments"


def _writers():
    """experiments/observation_writers.py: the independent writer (`Camera`, no jpbf
    operator in it) and its reading of a trajectory's fluid (`frames_of`)."""
    sys.path.insert(0, str(EXPERIMENTS))
    try:
        import observation_writers
    finally:
        sys.path.remove(str(EXPERIMENTS))
    return observation_writers


@pytest.fixture(scope="module")
def step_run(tmp_path_factory):
    root = tmp_path_factory.mktemp("step")
    scene = EXPERIMENTS / "scenes" / "column_step.toml"
    run = root / "step.h5"
    assert cli.main(["run", str(scene), "--out", str(run), "--quiet"]) == 0
    return root, run


def test_files_a_camera_writes_read_as_the_operators_do_at_the_truth(step_run):
    """The column released against a step (experiments/scenes/column_step.toml), observed by
    an independent writer (`Camera`, pixels of two spacings, written with h5py and csv): at
    the truth the operators read occupancy within 0.01 pixel fraction RMS (with and without
    a blur), heights within 1 % of the column's height, the front within 1 % of its
    travel."""
    import h5py

    root, run = step_run
    writers = _writers()
    spacing, lo, hi, time, frames = writers.frames_of(run)
    camera = writers.Camera(lo, hi, spacing, 2 * spacing)
    residual = {}
    for psf in (0.0, spacing):
        path = root / f"camera_{psf}.h5"
        with h5py.File(path, "w") as f:
            f["occupancy"] = np.stack([camera.occupancy(x, psf) for x in frames])
            f["time"] = time
            f.attrs["origin"], f.attrs["pixel"] = lo, 2 * spacing
            if psf:
                f.attrs["psf"] = psf
        residual[f"occupancy psf {psf}"] = (path, 0.01)
    columns = camera.x.reshape(-1, camera.fine).mean(axis=1)
    path = root / "camera_height.csv"
    with open(path, "w") as f:
        f.write("time,x,height\n")
        for t, x in zip(time, frames):
            f.writelines(
                f"{float(t)!r},{float(c)!r},{float(h)!r}\n"
                for c, h in zip(columns, camera.heights(x))
            )
    residual["height"] = (path, 0.01 * 0.4)
    path = root / "camera_front.csv"
    path.write_text(
        "time,front\n"
        + "".join(f"{float(t)!r},{float(camera.front(x))!r}\n" for t, x in zip(time, frames))
    )
    fronts = [camera.front(x) for x in frames]
    residual["front"] = (path, 0.01 * (max(fronts) - min(fronts)))
    for label, (path, bound) in residual.items():
        obs = observe.read(path)
        operator = jax.jit(observe.Operator.of(obs, spacing).__call__)
        got = np.stack(
            [np.asarray(operator(jnp.asarray(x), jnp.ones(len(x), bool))) for x in frames]
        )
        rms = float(np.sqrt(np.mean((got - obs.values) ** 2)))
        assert rms <= bound, (label, rms, bound)
        assert np.abs(obs.values).max() > 10 * bound  # the file holds something to miss


BAD = [
    ("time,front\n0.0,0.1\n0.0,0.2\n", "distinct"),
    ("time,x,height\n0.0,0.1,0.2\n0.1,0.2,0.1\n", "missing"),
    ("time,x,height\n0.0,0.1,-0.2\n", "negative"),
    ("t,front\n0.0,0.1\n", "not an observation"),
    ("time,front\n0.0,abc\n", "not a table of numbers"),
    ("time,front\n0.0,0.1\n0.1,0.2,0.3\n", "line 3 has 3 values for the 2 columns"),
    ("time,front\n0.0,0.1\n0.1\n", "line 3 has 1 values for the 2 columns"),
    ("time,front\n0.0,0.1\n0.1,x\n", "line 3, column front: 'x'"),
]


@pytest.mark.parametrize("text, expected", BAD)
def test_a_bad_observation_file_gets_one_error_line(tmp_path, capsys, text, expected):
    bad = tmp_path / "bad.csv"
    bad.write_text(text)
    with pytest.raises(ObservationError, match=expected):
        observe.read(bad)
    argv = ["fit", str(bad), "--scene", "dam_break_2d", "--params", "physics.viscosity"]
    assert cli.main([*argv, "--out", str(tmp_path / "f.json")]) == 2
    err = capsys.readouterr().err
    assert expected in err and len(err.strip().splitlines()) == 1
    assert "usecols" not in err  # the reader's own words, not a library's advice
    assert not (tmp_path / "f.json").exists()


def test_occupancy_outside_zero_to_one_and_windows_on_an_observation_are_refused(
    target, tmp_path, capsys
):
    import h5py

    bad = tmp_path / "occ.h5"
    with h5py.File(bad, "w") as f:
        f["occupancy"] = np.full((2, 3, 4), 1.5)
        f["time"] = [0.0, 0.1]
        f.attrs["origin"], f.attrs["pixel"] = [0.0, 0.0], 0.05
    with pytest.raises(ObservationError, match=r"in \[0, 1\]"):
        observe.read(bad)
    root, scene, run = target
    front = tmp_path / "front.csv"
    assert cli.main(["observe", str(run), "--as", "front", "--out", str(front)]) == 0
    argv = ["fit", str(front), "--scene", str(scene), "--params", "physics.viscosity"]
    assert cli.main([*argv, "--window", "1", "--out", str(tmp_path / "f.json")]) == 2
    assert "stored particle states" in capsys.readouterr().err
    assert not (tmp_path / "f.json").exists()


def test_jpbf_fit_recovers_viscosity_from_an_occupancy_file_from_a_start_3x_off(target, tmp_path):
    root, scene, run = target
    occupancy = tmp_path / "occ.h5"
    assert cli.main(["observe", str(run), "--as", "occupancy", "--out", str(occupancy)]) == 0
    out = tmp_path / "fit.json"
    argv = ["fit", str(occupancy), "--scene", str(scene), "--params", "physics.viscosity"]
    argv += ["--set", "physics.viscosity=0.027", "--precision", "float64", "--out", str(out)]
    assert cli.main(argv) == 0
    document = json.loads(out.read_text())
    assert document["kind"] == "occupancy" and document["precision"] == "float64"
    assert document["values"]["physics.viscosity"] == pytest.approx(0.08, rel=0.1)
    assert document["success"], document["reason"]
    assert document["stages"]["design"]["points"] == 16
    # FIT.json keys its standard errors as its values, and gives a reason only where a check
    # fails.
    assert set(document["standard_errors"]) == set(document["values"])
    error = document["standard_errors"]["physics.viscosity"]
    assert 0 < error["relative"] < 0.1
    assert error["value"] == pytest.approx(document["values"]["physics.viscosity"], rel=1e-12)
    checks = document["checks"]
    assert all("why" not in c for c in checks.values() if c["ok"]), checks
    assert set(checks["identifiable"]["relative_standard_errors"]) == {"physics.viscosity"}


def test_a_parameter_that_does_not_move_the_observation_is_reported_not_identifiable(
    target, tmp_path, capsys
):
    # s_corr's Δq with s_corr's strength at 10⁻⁸: the front cannot tell Δq.
    root, _, run = target
    scene = _scene_file(tmp_path, {"viscosity": 0.08, "scorr_k": 1e-8})
    front = tmp_path / "front.csv"
    assert cli.main(["observe", str(run), "--as", "front", "--out", str(front)]) == 0
    out = tmp_path / "fit.json"
    argv = ["fit", str(front), "--scene", str(scene), "--params", "physics.scorr_dq"]
    argv += ["--design-points", "8", "--starts", "1", "--horizons", "1"]
    argv += ["--precision", "float64", "--out", str(out)]
    assert cli.main(argv) == 0
    document = json.loads(out.read_text())
    assert not document["success"] and "not identifiable" in document["reason"]
    assert "not trustworthy" in capsys.readouterr().err


@pytest.mark.slow
def test_standard_errors_match_the_spread_of_fits_over_noise_draws(target, tmp_path):
    # Eight occupancy observations of one run, each with its own noise draw; c fitted alone
    # from each. The Gauss–Newton standard error should match the fits' spread within 2×.
    from jpbf.inverse import identify
    from jpbf.io import Trajectory
    from jpbf.scene import load

    root, scene_file, run = target
    with Trajectory(run) as traj:
        clean = observe.measure(traj, "occupancy")
    scene = load(str(scene_file), {"physics.viscosity": 0.06})
    values, errors = [], []
    for seed in range(8):
        path = observe.write(observe.with_noise(clean, 0.02, seed), tmp_path / f"o{seed}.h5")
        ident, _ = identify.prepare(path, scene, ["physics.viscosity"], precision="float64")
        result = identify.identify(ident, design_points=0, horizons=(1.0,))
        values.append(result.values["viscosity"])
        errors.append(result.standard_errors["viscosity"]["relative"])
    spread = float(np.std(np.log(values), ddof=1))
    assert 0.5 < spread / float(np.mean(errors)) < 2.0, (spread, errors)
