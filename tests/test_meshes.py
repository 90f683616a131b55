"""Meshes to particles: inside tests, fills, shells, scenes (jpbf.scene.meshes)."""

import numpy as np
import pytest
import trimesh
from scipy.spatial import cKDTree

import jpbf
from jpbf.scene import meshes as geo

SPACING = 0.01


def _holed_sphere(radius=0.06, cap=0.8):
    """An icosphere with its bottom cap cut away (y < −cap·r): not watertight."""
    sphere = trimesh.creation.icosphere(3, radius=radius)
    keep = sphere.triangles_center[:, 1] > -cap * radius
    holed = trimesh.Trimesh(sphere.vertices, sphere.faces[keep], process=False)
    assert not holed.is_watertight
    return sphere, holed


def _fill(mesh, role="fluid", thickness=2 * SPACING):
    return geo.mesh_particles(mesh, role, SPACING, np.zeros(3), thickness)


def test_winding_number_of_closed_and_open_meshes():
    sphere, holed = _holed_sphere()
    points = np.array([[0.0, 0.0, 0.0], [0.2, 0.0, 0.0], [0.0, 0.05, 0.0]])
    np.testing.assert_allclose(
        geo.winding_number(sphere.vertices[sphere.faces], points), [1, 0, 1], atol=1e-5
    )
    w = geo.winding_number(holed.vertices[holed.faces], points)
    assert w[0] > 0.8 and abs(w[1]) < 0.05 and w[2] > 0.9  # the hole lowers, not flips, w


@pytest.mark.parametrize("shape", ["sphere", "rotated_box", "bottle_cavity", "holed_sphere"])
def test_filled_volume_matches_the_mesh(shape):
    if shape == "sphere":
        mesh = trimesh.creation.icosphere(4, radius=0.1)
        reference = mesh.volume
    elif shape == "rotated_box":
        mesh = trimesh.creation.box([0.17, 0.09, 0.13])
        mesh.apply_transform(geo.transform_matrix(1.0, [30.0, 20.0, 10.0], [0.3, 0.3, 0.3]))
        reference = 0.17 * 0.09 * 0.13
    elif shape == "bottle_cavity":
        mesh = geo.revolve(geo.bottle_profiles()[1])
        reference = mesh.volume
    else:  # non-watertight: the fill must close the hole and match the whole sphere
        full, mesh = _holed_sphere(radius=0.1)
        reference = full.volume
    filled = len(_fill(mesh)) * SPACING**3
    assert abs(filled / reference - 1) < 0.03, (filled, reference)


def test_fast_inside_test_agrees_with_the_exact_winding_number():
    # The low-poly rabbit (objects overlapping, winding numbers of 2 inside overlaps) with its
    # feet cut off, so it has holes. Reference: the exact winding number at every lattice
    # point (no band, no regions).
    objects = [
        m
        for _, m in geo.load_meshes(
            geo.resolve_path("rabbit.obj", None), geo.transform_matrix(0.06)
        )
    ]
    objects = [
        trimesh.Trimesh(m.vertices, m.faces[m.triangles_center[:, 1] > 0.036], process=False)
        for m in objects
    ]
    objects = [m for m in objects if len(m.faces)]
    rabbit = geo.merged([("", m) for m in objects])
    assert not rabbit.is_watertight
    spacing = SPACING
    filled = geo.mesh_particles(objects, "fluid", spacing, np.zeros(3), 2 * spacing)
    grid = geo.LatticeGrid.covering(
        rabbit.bounds[0] - 0.03, rabbit.bounds[1] + 0.03, np.zeros(3), spacing
    )
    points = grid.points()
    exact = points[geo.winding_number(rabbit.vertices[rabbit.faces], points) > 0.5]
    assert len(exact) > 1000
    as_set = lambda p: set(map(tuple, np.round(p / spacing - 0.5).astype(int)))  # noqa: E731
    assert len(as_set(filled) ^ as_set(exact)) <= 0.002 * len(exact)


def test_bunny_fill_matches_the_volume_its_open_surface_encloses():
    bunny = geo.load_meshes(geo.resolve_path("bunny.ply", None), geo.transform_matrix(1.5))[0][1]
    assert not bunny.is_watertight
    # trimesh's divergence-theorem volume of the open surface is close (the holes are small).
    filled = len(_fill(bunny)) * SPACING**3
    assert abs(filled / bunny.volume - 1) < 0.04, (filled, bunny.volume)


@pytest.mark.parametrize("role", ["container", "obstacle"])
@pytest.mark.parametrize("holed", [False, True])
def test_sampled_shell_has_no_gap_wider_than_the_spacing(role, holed):
    full, mesh = _holed_sphere(radius=0.06)
    shell = _fill(mesh if holed else full, role)
    # Every point of the closed surface (the hole's cap included) has a static particle
    # within one spacing, and the shell is about thickness/spacing layers deep.
    # The container closes the hole: the whole sphere is covered. The obstacle's skin lies
    # inside the surface, which across the hole is the flatter w = 1/2 sheet: its own
    # triangles are covered.
    surface, _ = trimesh.sample.sample_surface_even(
        full if role == "container" else mesh if holed else full, 20000, seed=1
    )
    gap, _ = cKDTree(shell).query(surface)
    # Container (outside the surface): within one spacing; obstacle skin (inside): 1.1 spacings.
    assert gap.max() <= (1.0 if role == "container" else 1.1) * SPACING
    radius = np.linalg.norm(shell, axis=1)
    if role == "container":
        assert radius.min() > 0.06 - 0.5 * SPACING and radius.max() < 0.06 + 2 * SPACING + SPACING
    else:
        assert radius.max() < 0.06 + 0.5 * SPACING and radius.min() > 0.06 - 3 * SPACING


def test_an_open_sheet_has_no_inside(tmp_path):
    sheet = trimesh.Trimesh(
        [[0, 0, 0], [0.2, 0, 0], [0.2, 0, 0.2], [0, 0, 0.2]], [[0, 1, 2], [0, 2, 3]]
    )
    path = tmp_path / "sheet.stl"
    sheet.export(path)
    raw = _scene(str(path), "fluid", translation=[0.1, 0.1, 0.1])
    with pytest.raises(jpbf.SceneError, match=r"mesh\[0\].*has no inside") as err:
        jpbf.build(jpbf.validate(raw))
    assert "\n" not in str(err.value)


def _scene(file, role, **mesh):
    return {
        "dim": 3,
        "steps": 10,
        "domain": {"min": [0.0, 0.0, 0.0], "max": [0.4, 0.4, 0.4]},
        "particles": {"spacing": SPACING},
        "mesh": [{"file": file, "role": role, **mesh}],
    }


def test_transform_scales_then_rotates_then_translates():
    m = geo.transform_matrix(2.0, [0.0, 0.0, 90.0], [1.0, 0.0, 0.0])
    np.testing.assert_allclose(m @ [1.0, 0.0, 0.0, 1.0], [1.0, 2.0, 0.0, 1.0], atol=1e-12)
    m = geo.transform_matrix(1.0, [90.0, 0.0, 90.0], [0.0, 0.0, 0.0])  # x first, then z
    np.testing.assert_allclose(m @ [0.0, 1.0, 0.0, 1.0], [0.0, 0.0, 1.0, 1.0], atol=1e-12)


def test_an_obj_with_several_objects_gives_one_group_each_or_one_merged():
    raw = _scene(
        "rabbit.obj",
        "obstacle",
        name="rabbit",
        scale=0.06,
        translation=[0.2, 0.05, 0.2],
        split=True,
        boundary="particles",
    )
    built = jpbf.build(jpbf.validate(raw))
    names = sorted(built.groups)
    assert len(names) == 9 and all(n.startswith("rabbit.") for n in names)
    merged = jpbf.build(jpbf.validate({**raw, "mesh": [{**raw["mesh"][0], "split": False}]}))
    assert list(merged.groups) == ["rabbit"]
    only = jpbf.build(
        jpbf.validate({**raw, "mesh": [{**raw["mesh"][0], "split": False, "object": "sphere1"}]})
    )
    assert 0 < only.state.n_particles < merged.state.n_particles
    with pytest.raises(jpbf.SceneError, match="no object 'nose'"):
        jpbf.build(jpbf.validate({**raw, "mesh": [{**raw["mesh"][0], "object": "nose"}]}))


def test_mesh_file_relative_to_the_scene_file_and_bad_keys(tmp_path):
    trimesh.creation.icosphere(3, radius=0.08).export(tmp_path / "ball.stl")
    (tmp_path / "s.toml").write_text(
        "dim = 3\nsteps = 5\n[domain]\nmin = [0.0, 0.0, 0.0]\nmax = [0.3, 0.3, 0.3]\n"
        '[particles]\nspacing = 0.01\n[[mesh]]\nfile = "ball.stl"\nrole = "fluid"\n'
        "translation = [0.15, 0.15, 0.15]\n"
    )
    built = jpbf.build(jpbf.load(str(tmp_path / "s.toml")))
    ball = trimesh.creation.icosphere(3, radius=0.08)
    assert abs(built.state.n_particles * SPACING**3 / ball.volume - 1) < 0.03
    with pytest.raises(jpbf.SceneError, match="unknown key 'mesh\\[0\\].rotaton'.*'rotation'"):
        jpbf.validate(_scene("ball.stl", "fluid", rotaton=[0, 0, 0]))
    with pytest.raises(jpbf.SceneError, match="mesh file 'nope.obj' not found"):
        jpbf.build(jpbf.validate(_scene("nope.obj", "fluid")))


def test_fluid_in_a_container_never_overlaps_static_particles():
    raw = _scene(
        "bunny.ply",
        "container",
        name="bunny",
        scale=1.5,
        translation=[0.2, 0.0, 0.2],
        boundary="particles",
    )
    raw["mesh"].append({**raw["mesh"][0], "role": "fluid", "name": "water"})
    raw["fluid"] = [
        {"min": [0.1, 0.05, 0.1], "max": [0.3, 0.12, 0.3], "name": "box"}
    ]  # overlaps the shell
    built = jpbf.build(jpbf.validate(raw))
    x, static = np.asarray(built.state.position), np.asarray(built.state.static)
    gap, _ = cKDTree(x[static]).query(x[~static])
    assert gap.min() >= 0.99 * SPACING
    assert built.groups["water"].sum() > 500 and built.groups["bunny"].sum() > 500


@pytest.mark.parametrize("boundary", ["particles", "implicit"])
def test_no_fluid_leaves_a_closed_container_after_settling(boundary):  # about 15 s
    """Water fills a sphere container whose mesh has a hole in its bottom; after 0.4 s of
    settling no fluid particle has crossed the shell: none lies more than half a spacing
    outside the sphere (its own half-width; the shell's first lattice layer lies 0 to 1
    spacing outside). Measured: up to 0.16 spacings out, pressed into that layer. The
    implicit container's field closes the hole where the winding number is ½."""
    _, holed = _holed_sphere(radius=0.06)
    holed.apply_translation([0.1, 0.1, 0.1])
    import os
    import tempfile

    with tempfile.TemporaryDirectory() as tmp:
        path = os.path.join(tmp, "holed.stl")
        holed.export(path)
        raw = {
            "dim": 3,
            "duration": 0.4,
            "domain": {"min": [0.0, 0.0, 0.0], "max": [0.2, 0.2, 0.2]},
            "particles": {"spacing": SPACING},
            "mesh": [
                {"file": path, "role": "container", "name": "shell", "boundary": boundary},
                {"file": path, "role": "fluid", "name": "water", "clip_max": [0.2, 0.12, 0.2]},
            ],
            "solver": {"dt": 0.004},
        }
        scene = jpbf.validate(raw)
        built = jpbf.build(scene)
    sim = jpbf.simulator_for(built.config)
    last = None
    for frame in sim.frames(built.params, built.state, scene.steps, 50):
        last = frame
    x = last.state.position[~last.state.static]
    assert len(x) > 300
    r = np.linalg.norm(x - 0.1, axis=1)
    assert np.count_nonzero(r > 0.06 + 0.5 * SPACING) == 0, r.max()


def _fluid_frames(name, duration):
    scene = jpbf.load(name, {"duration": duration})
    built = jpbf.build(scene)
    sim = jpbf.simulator_for(built.config)
    frames = list(sim.frames(built.params, built.state, scene.steps, scene.save_every))
    fluid = ~np.asarray(built.state.static)
    return scene, [f.state.position[fluid].astype(np.float64) for f in frames]


@pytest.mark.slow  # 3D, 9 443 particles, 0.99 s
def test_bunny_container_holds_its_water_until_it_unlocks():
    """No fluid particle lies farther outside the bunny's surface than the shell is thick."""
    scene, positions = _fluid_frames("bunny_container", 0.99)  # the shell unlocks at 1 s
    entry = scene.data["mesh"][0]
    mesh = geo.merged(
        geo.load_meshes(
            geo.resolve_path(entry["file"], None),
            geo.transform_matrix(entry["scale"], entry["rotation"], entry["translation"]),
        )
    )
    surface = cKDTree(trimesh.sample.sample_surface(mesh, 200_000, seed=0)[0])
    thickness = scene.data["solver"]["kernel_radius"]  # the shell's default thickness
    for x in positions:
        outside = geo.winding_number(mesh.triangles, x) < 0.5
        assert not np.any(surface.query(x[outside])[0] > thickness)


@pytest.mark.slow  # 3D, 2 s of the pour
def test_wine_leaves_the_bottle_through_its_neck():
    """Of the wine that leaves the bottle (radially outside the glass, or below its base),
    all but at most 2 of 4 212 particles first leave it above the shoulder: out of the
    neck, not through the glass (measured: 1)."""
    scene, positions = _fluid_frames("wine_bottle_gravity", 2.0)
    glass, _ = geo.bottle_profiles()
    outer = glass[1 : np.argmax(glass[:, 1]) + 1]  # up the outside, from the base's rim to the lip
    origin = np.asarray(scene.data["mesh"][0]["translation"])
    spacing = scene.data["particles"]["spacing"]
    first_exit = np.full(len(positions[0]), np.nan)
    for x in positions:
        x = x - origin
        r, y = np.hypot(x[:, 0], x[:, 2]), x[:, 1]
        out = (r > np.interp(y, outer[:, 1], outer[:, 0]) + spacing / 2) | (y < -spacing / 2)
        out |= y > glass[:, 1].max() + spacing / 2
        new = out & np.isnan(first_exit)
        first_exit[new] = y[new]
    shoulder = 0.6 - 0.15  # bottle_profiles' defaults: height - neck_length
    assert np.sum(~np.isnan(first_exit)) > 500  # it pours
    assert np.sum(first_exit < shoulder) <= 2
