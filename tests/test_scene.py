import numpy as np
import pytest
from conftest import box_scene

import jpbf
from jpbf import cli
from jpbf import scene as sc


def _error(capsys, *argv):
    code = cli.main(list(argv))
    err = capsys.readouterr().err
    return code, err


# By default at twice each scene's spacing: sampling the mesh scenes at their own takes most
# of a minute (that case runs in make test-slow).
@pytest.mark.parametrize(
    "coarsen", [2.0, pytest.param(1.0, marks=pytest.mark.slow)], ids=["coarse", "own-spacing"]
)
def test_every_builtin_scene_validates_and_builds(coarsen):
    names = jpbf.builtin_names()
    assert {"dam_break", "dam_break_2d", "hydrostatic", "drop"} <= set(names)
    for name in names:
        spacing = jpbf.load(name).data["particles"]["spacing"]
        scene = jpbf.load(name, {"particles.spacing": coarsen * spacing})
        built = jpbf.build(scene)
        assert built.state.n_particles > 100, name
        assert built.state.position.shape[1] == scene.dim, name


def test_lattice_centres_follow_the_documented_rule():
    points = sc.lattice_box([0.0, 0.0], [0.1, 0.04], 0.02)
    assert points.shape == (10, 2)
    np.testing.assert_allclose(np.unique(points[:, 0]), 0.01 + 0.02 * np.arange(5))
    np.testing.assert_allclose(np.unique(points[:, 1]), [0.01, 0.03])


def test_resolved_scene_round_trips_through_toml():
    scene = jpbf.load("hydrostatic", {"solver.iterations": 7})
    again = jpbf.validate(sc.parse(scene.to_toml()))
    assert again.data == scene.data
    assert again.data["solver"]["iterations"] == 7
    assert again.steps == 200  # duration 1.0 s at dt 0.005


def test_overrides_reach_every_key_and_are_validated():
    scene = jpbf.load(
        "dam_break_2d", {"fluid.0.max": [0.2, 0.4], "physics.vorticity": 0.5, "steps": 3}
    )
    assert scene.data["fluid"][0]["max"] == [0.2, 0.4]
    assert scene.steps == 3
    built = jpbf.build(scene)
    assert built.config.vorticity and float(built.params.vorticity) == 0.5
    with pytest.raises(jpbf.SceneError, match="unknown key 'solver.iteratons'.*'iterations'"):
        jpbf.load("dam_break_2d", {"solver.iteratons": 3})


def test_fluid_overlapping_static_is_removed():
    raw = box_scene(2)
    raw["static"] = [{"min": [0.0, 0.0], "max": [0.1, 0.1], "boundary": "particles"}]
    built = jpbf.build(jpbf.validate(raw))
    x = np.asarray(built.state.position)
    static = np.asarray(built.state.static)
    d = np.linalg.norm(x[~static][:, None] - x[static][None], axis=-1)
    assert d.min() > 0.5 * 0.02
    assert static.sum() == 25


BAD = [
    ({"dim": 4}, "dim must be one of 2, 3"),
    ({"solver": {"dt": -0.1}}, "solver.dt must be positive"),
    ({"solver": {"dt": "fast"}}, "solver.dt must be a number"),
    ({"solver": {"kernel_radius": 0.0}}, "solver.kernel_radius must be positive"),
    ({"particles": {"spacing": 0}}, "particles.spacing must be positive"),
    ({"solver": {"iterations": 2.5}}, "solver.iterations must be an integer"),
    ({"physics": {"gravity": [0.0, -9.81, 0.0]}}, "physics.gravity must have 2 components"),
    ({"fluid": [{"min": [0.0, 0.0], "max": [0.9, 0.2]}]}, r"fluid\[0\] .* lies outside the domain"),
    (
        {"solver": {"relaxtion": 0.1}},
        "unknown key 'solver.relaxtion' \\(did you mean 'relaxation'\\?\\)",
    ),
    ({"sovler": {"dt": 0.1}}, "unknown key 'sovler' \\(did you mean 'solver'\\?\\)"),
    # A word near no valid key gets the list, not the nearest ('keys' would mislead).
    (
        {"motion": [{"bodies": "a", "keys": [{"t": 0.0}]}]},
        "unknown key 'motion\\[0\\].bodies' \\(valid: group, keys, pivot\\)",
    ),
    ({"output": {"save_every": True}}, "output.save_every must be an integer"),
    ({"physics": {"scorr_dq": 1.0}}, "physics.scorr_dq must be below 1"),
]


@pytest.mark.parametrize("change,message", BAD)
def test_bad_scene_values_are_rejected_with_the_key_named(change, message):
    raw = box_scene(2)
    for key, value in change.items():
        if isinstance(value, dict):
            raw.setdefault(key, {}).update(value)
        else:
            raw[key] = value
    with pytest.raises(jpbf.SceneError, match=message):
        jpbf.build(jpbf.validate(raw))


def test_a_2d_motion_key_takes_its_angle_as_a_number_or_a_list_of_one():
    """`rotation = 15.0` in a 2D key (one angle about z) means the same as `[15.0]`; in 3D a
    number is still an error (three angles)."""
    number, listed = box_scene(2), box_scene(2)
    for raw, angle in ((number, 15.0), (listed, [15.0])):
        raw["static"] = [{"name": "paddle", "min": [0.3, 0.0], "max": [0.34, 0.1]}]
        raw["motion"] = [{"group": "paddle", "keys": [{"t": 0.0}, {"t": 0.1, "rotation": angle}]}]
    a, b = jpbf.validate(number), jpbf.validate(listed)
    assert a.data["motion"] == b.data["motion"]
    assert a.data["motion"][0]["keys"][1]["rotation"] == [15.0]
    three = box_scene(3)
    three["static"] = [{"name": "paddle", "min": [0.3, 0.0, 0.0], "max": [0.34, 0.1, 0.1]}]
    three["motion"] = [{"group": "paddle", "keys": [{"t": 0.0}, {"t": 0.1, "rotation": 15.0}]}]
    with pytest.raises(jpbf.SceneError, match="rotation"):
        jpbf.validate(three)


def _write(tmp_path, text):
    path = tmp_path / "scene.toml"
    path.write_text(text)
    return str(path)


@pytest.mark.parametrize(
    "text,message",
    [
        ("dim = 2\n[domain\nmin = [0, 0]", "malformed TOML"),
        (
            sc.dump_toml(box_scene(2)).replace("[solver]", "[solver]\nfoo = 1"),
            "unknown key 'solver.foo'",
        ),
        (
            sc.dump_toml(box_scene(2)).replace("spacing = 0.02", "spacing = -0.02"),
            "particles.spacing must be positive",
        ),
        (
            sc.dump_toml(box_scene(2)).replace("steps = 40", "steps = 40\nduration = 1.0"),
            "not both",
        ),
    ],
)
def test_cli_answers_bad_scene_files_with_one_error_line(tmp_path, capsys, text, message):
    code, err = _error(capsys, "run", _write(tmp_path, text), "--out", str(tmp_path / "x.h5"))
    assert code == 2
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error:")
    assert message in lines[0]
    assert not (tmp_path / "x.h5").exists()


@pytest.mark.parametrize(
    "argv,message",
    [
        (["run", "no/such/scene.toml"], "not found"),
        (["run", "dam_brake"], "did you mean 'dam_break'"),
        (["run", "dam_break_2d", "--set", "solver.dt"], "KEY=VALUE"),
        (["run", "dam_break_2d", "--set", "solver.dt=0"], "solver.dt must be positive"),
        (["run", "dam_break_2d", "--steps", "0"], "steps must be positive"),
        (["run", "dam_break_2d", "--precision", "float16"], "invalid choice"),
        (["info", "missing.h5"], "not found"),
        (["frobnicate"], "invalid choice"),
        (["scenes", "show", "nope"], "no built-in scene 'nope'"),
    ],
)
def test_cli_bad_arguments(capsys, argv, message):
    code, err = _error(capsys, *argv)
    lines = err.strip().splitlines()
    assert code == 2 and len(lines) == 1 and lines[0].startswith("error:")
    assert message in lines[0]


def test_cli_rejects_a_file_that_is_not_a_trajectory(tmp_path, capsys):
    import h5py

    junk = tmp_path / "junk.h5"
    junk.write_bytes(b"not hdf5 at all")
    code, err = _error(capsys, "info", str(junk))
    assert code == 2 and err.startswith("error:") and "not a readable HDF5" in err
    foreign = tmp_path / "foreign.h5"
    with h5py.File(foreign, "w") as f:
        f["x"] = 1
    code, err = _error(capsys, "info", str(foreign))
    assert code == 2 and "not a jpbf trajectory" in err


def test_scenes_lists_and_shows(capsys):
    assert cli.main(["scenes"]) == 0
    listing = capsys.readouterr().out
    assert "dam_break_2d" in listing and "hydrostatic" in listing
    rows = listing.splitlines()
    assert len(rows) == len(sc.builtin_names())
    # Every description starts in one column and is a whole sentence (not the first line of
    # a wrapped comment).
    starts = {len(row) - len(row.split(None, 1)[1]) for row in rows}
    assert len(starts) == 1, rows
    assert all(row.rstrip().endswith((".", ")")) for row in rows), rows
    assert cli.main(["scenes", "show", "drop"]) == 0
    shown = capsys.readouterr().out
    assert jpbf.validate(sc.parse(shown)).dim == 3
