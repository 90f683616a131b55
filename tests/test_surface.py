"""Surfaces (marching cubes on particle fields), `jpbf mesh`, and `jpbf render --png/--mp4`."""

import sys
from pathlib import Path

import numpy as np
import pytest
import trimesh
from conftest import box_scene, tank_scene
from skimage.measure import marching_cubes

import jpbf
from jpbf import cli
from jpbf.io import surface as sf

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "experiments"))
import surface_bench  # noqa: E402  (the pools it measures against splashsurf)


def _lattice(n, spacing):
    axis = spacing * (0.5 + np.arange(n))
    return np.stack(np.meshgrid(axis, axis, axis, indexing="ij"), -1).reshape(-1, 3)


@pytest.mark.parametrize("method", sf.METHODS)
def test_a_block_of_particles_gives_a_closed_box_of_its_volume(method):
    spacing = 0.02
    points = _lattice(8, spacing)
    mesh = sf.reconstruct(points, spacing, method).mesh
    assert mesh.is_watertight
    # Each particle stands for spacing³ of water: the block is (8·spacing)³. The colour
    # field's c = 1/2 surface rounds the edges and corners (measured 4 % short at n = 10);
    # the distance surface lies 0.75 spacing beyond the outer centres, a quarter spacing more
    # than the lattice volume's faces (measured 10 % over).
    assert abs(mesh.volume / (8 * spacing) ** 3 - 1) < (0.10 if method == "sph" else 0.15)
    lo, hi = mesh.bounds
    np.testing.assert_allclose(hi - lo, 8 * spacing, rtol=0.12)


def test_a_ball_of_particles_gives_a_ball():
    spacing = 0.01
    points = _lattice(20, spacing) - 0.1
    points = points[np.linalg.norm(points, axis=1) < 0.08]
    mesh = sf.reconstruct(points, spacing).mesh
    assert mesh.is_watertight and abs(mesh.volume / (4 / 3 * np.pi * 0.08**3) - 1) < 0.10
    radius = np.linalg.norm(mesh.vertices, axis=1)
    assert radius.std() < 0.1 * spacing * 4  # round, not blocky
    assert abs(radius.mean() - 0.08) < spacing


def test_a_thin_irregular_pool_gives_one_surface_without_holes():
    """Pools one to three particles deep, thinned and jittered as a settled splash is: one
    closed surface with no hole through it (Euler number 2), each particle weighted by its
    own volume (`particle_volumes`, as splashsurf weighs them); droplets apart are allowed.
    With every particle given the rest lattice's volume the thin pools tear open. (Thinned
    by a fifth and jittered by a quarter spacing, three layers still open a hole.)"""
    torn = 0
    for layers, drop, jitter in ((1, 0.0, 0.1), (2, 0.1, 0.15), (3, 0.1, 0.2)):
        for seed in range(2):
            points = surface_bench.pool(seed, layers, drop, jitter)
            mesh = sf.reconstruct(points, 0.01).mesh
            parts = mesh.split(only_watertight=False)
            assert mesh.is_watertight and all(p.euler_number == 2 for p in parts), (layers, seed)
            assert max(len(p.faces) for p in parts) > 0.99 * len(mesh.faces)  # one pool
            field, origin, cell = sf.colour_field(points, 0.01, volumes="lattice")
            vertices, faces, _, _ = marching_cubes(field, 0.5, spacing=(cell, cell, cell))
            torn += trimesh.Trimesh(vertices, faces, process=True).euler_number != 2
    assert torn >= 4


def test_frames_spec():
    assert sf.parse_frames(None, 4) == [0, 1, 2, 3]
    assert sf.parse_frames("1,-1", 4) == [1, 3]
    assert sf.parse_frames("::2", 5) == [0, 2, 4]
    with pytest.raises(ValueError, match="out of range"):
        sf.parse_frames("7", 4)


@pytest.fixture(scope="module")
def run3d(tmp_path_factory):
    raw = box_scene(3, spacing=0.02)
    raw["steps"] = 30
    out = tmp_path_factory.mktemp("surf") / "box.h5"
    jpbf.run(jpbf.validate(raw), out, precision="float64", progress=False)
    return out


def test_mesh_command_writes_a_closed_surface_per_frame(run3d, tmp_path, capsys):
    assert cli.main(["mesh", str(run3d), "--frames", "0,-1", "--out", str(tmp_path / "m")]) == 0
    files = sorted((tmp_path / "m").glob("*.ply"))
    assert [f.name for f in files] == ["frame_00000.ply", "frame_00003.ply"]
    with jpbf.Trajectory(run3d) as traj:
        n_fluid = int((~traj.static).sum())
        spacing = float(traj.attrs["spacing"])
    for f in files:
        mesh = trimesh.load(f)
        assert mesh.is_watertight
        assert 0.8 < mesh.volume / (n_fluid * spacing**3) < 1.25
    assert "watertight" in capsys.readouterr().out
    # Existing files are not overwritten; bad input is one line and exit 2.
    assert cli.main(["mesh", str(run3d), "--frames", "0", "--out", str(tmp_path / "m")]) == 2
    assert cli.main(["mesh", str(run3d), "--frames", "x", "--out", str(tmp_path / "m2")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 2 and all(line.startswith("error:") for line in err)
    assert (
        cli.main(
            [
                "mesh",
                str(run3d),
                "--frames",
                "-1",
                "--format",
                "obj",
                "--method",
                "distance",
                "--out",
                str(tmp_path / "o"),
            ]
        )
        == 0
    )
    assert trimesh.load(tmp_path / "o" / "frame_00003.obj").is_watertight


def test_render_mp4_has_one_video_frame_per_trajectory_frame(run3d, tmp_path):
    import imageio.v3 as iio

    out = tmp_path / "v.mp4"
    assert (
        cli.main(["render", str(run3d), "--mp4", str(out), "--frames", "0:4", "--fps", "10"]) == 0
    )
    video = iio.imread(out, index=None)
    assert video.shape[0] == 4 and video.ndim == 4 and video.shape[-1] == 3
    # Not blank: the picture changes between the first and the last frame (the block falls).
    assert np.abs(video[0].astype(int) - video[-1].astype(int)).mean() > 0.5


def test_render_png_with_surface_and_bad_options(run3d, tmp_path, capsys, monkeypatch):
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    png = tmp_path / "s.png"
    assert (
        cli.main(["render", str(run3d), "--png", str(png), "--surface", "--camera", "30,-45"]) == 0
    )
    assert png.stat().st_size > 10_000
    assert cli.main(["render", str(run3d)]) == 2
    assert cli.main(["render", str(run3d), "--png", str(tmp_path / "x.png"), "--camera", "up"]) == 2
    assert cli.main(["view", "dam_break"]) == 2  # no display here: one line, no traceback
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 3 and all(line.startswith("error:") for line in err)


@pytest.mark.skipif(
    not __import__("shutil").which("xvfb-run")
    or __import__("importlib").util.find_spec("polyscope") is None,
    reason="needs xvfb-run and polyscope (in the test extra; .ci/run installs xvfb)",
)
def test_view_opens_a_window_under_xvfb_and_g_unlocks_a_scene_with_events(tmp_path):
    # A small 3D tank whose walls are one static group with a schedule that unlocks them at
    # 1 s; `g` at frame 2 unlocks them now, and the schedule must not lock them again on the
    # next step. (A built-in mesh scene would spend most of the test sampling its mesh.)
    import subprocess
    import sys

    from jpbf import scene as sc

    raw = tank_scene(3, spacing=0.02, depth=0.1, width=0.12, layers=2)
    for box in raw["static"]:
        box["name"] = "shell"
    raw["events"] = [{"t": 1.0, "action": "unlock", "group": "shell"}]
    scene = tmp_path / "tank.toml"
    scene.write_text(sc.dump_toml(raw))
    shot = tmp_path / "view.png"
    argv = [
        "view",
        str(scene),
        "--frames",
        "6",
        "--unlock-at",
        "2",
        "--screenshot",
        str(shot),
    ]
    run = subprocess.run(
        ["xvfb-run", "-a", "-s", "-screen 0 800x600x24", sys.executable, "-m", "jpbf.cli", *argv],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert run.returncode == 0, run.stderr[-2000:]
    assert "6 frames drawn; 0 particles static at the end" in run.stdout, run.stdout
    fastest = float(run.stdout.split("started static at ")[1].split(" m/s")[0])
    assert fastest > 0.05  # the shell falls as fluid
    import imageio.v3 as iio

    image = iio.imread(shot)
    assert image.shape[0] > 100 and image[..., :3].std() > 5  # something was drawn


@pytest.mark.skipif(
    not __import__("shutil").which("xvfb-run")
    or __import__("importlib").util.find_spec("polyscope") is None,
    reason="needs xvfb-run and polyscope (in the test extra; .ci/run installs xvfb)",
)
def test_view_draws_the_domain_and_implicit_bodies_that_follow_their_motion(tmp_path):
    """A tank of implicit boxes, one of them turning by keys: every body is drawn (as a
    surface), with the domain's outline; a box's surface and the moved pose are checked
    apart from the window (`body_surface`, `_pose_matrix` against `bodies.Pose`)."""
    import subprocess
    import sys

    import jax.numpy as jnp

    from jpbf import scene as sc
    from jpbf.physics import bodies
    from jpbf.viz.view import _pose_matrix, body_surface, box_outline

    raw = tank_scene(3, spacing=0.02, depth=0.1, width=0.12, layers=2)
    for box in raw["static"]:
        box["boundary"] = "implicit"
    lo = raw["fluid"][0]["min"]
    raw["static"].append(  # a paddle standing in the water, turning about its centre
        {
            "name": "paddle",
            "min": [lo[0] + 0.04, lo[1], lo[2] + 0.04],
            "max": [lo[0] + 0.06, lo[1] + 0.06, lo[2] + 0.08],
            "boundary": "implicit",
        }
    )
    raw["motion"] = [
        {"group": "paddle", "keys": [{"t": 0.0}, {"t": 0.1, "rotation": [0.0, 0.0, 20.0]}]}
    ]
    scene = tmp_path / "tank.toml"
    scene.write_text(sc.dump_toml(raw))
    run = subprocess.run(
        ["xvfb-run", "-a", "-s", "-screen 0 800x600x24", sys.executable, "-m", "jpbf.cli"]
        + ["view", str(scene), "--frames", "4", "--screenshot", str(tmp_path / "v.png")],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert run.returncode == 0, run.stderr[-2000:]
    assert "implicit bodies drawn: 6" in run.stdout, run.stdout
    # The pieces the window uses: a box's surface holds its corners, the outline has 12 edges
    # of one axis each, and the pose matrix moves points as the pose does.
    body = bodies.box_body("b", (0.0, 0.1, 0.2), (0.3, 0.4, 0.5))
    vertices, faces = body_surface(body)
    assert faces.shape == (12, 3) and np.ptp(vertices, axis=0).tolist() == pytest.approx([0.3] * 3)
    corners, edges = box_outline(np.zeros(3), np.ones(3))
    assert len(edges) == 12
    assert all(np.count_nonzero(corners[a] != corners[b]) == 1 for a, b in edges)
    angle = np.radians(30.0)
    rotation = np.array(
        [[np.cos(angle), -np.sin(angle), 0.0], [np.sin(angle), np.cos(angle), 0.0], [0, 0, 1.0]]
    )
    pose = bodies.Pose(
        jnp.asarray(rotation), jnp.asarray([0.1, 0.0, 0.0]), jnp.asarray([0.2, 0.3, 0.0])
    )
    points = np.random.default_rng(0).uniform(0, 1, (5, 3))
    matrix = _pose_matrix(pose)
    moved = points @ matrix[:3, :3].T + matrix[:3, 3]
    np.testing.assert_allclose(moved, np.asarray(pose.to_world(jnp.asarray(points))), atol=1e-12)


def test_the_viewer_s_floor_is_the_domain_s_bottom_face():
    from jpbf.viz.view import floor_quad

    floor, faces = floor_quad((0.0, 0.1, 0.2), (1.0, 0.6, 0.3))
    assert np.all(floor[:, 1] == 0.1) and faces.shape == (2, 3)
    assert sorted(map(tuple, floor[:, [0, 2]])) == [(0, 0.2), (0, 0.3), (1, 0.2), (1, 0.3)]
    # The two triangles cover the face once: their areas add up to the face's.
    area = sum(
        0.5 * np.linalg.norm(np.cross(floor[b] - floor[a], floor[c] - floor[a]))
        for a, b, c in faces
    )
    assert area == pytest.approx(1.0 * 0.1)
