"""Per-frame checks beyond the density error (`jpbf.physics.diagnostics`): the bulk number density,
expansion, free-surface detection and the leak count, and the one-line warnings of a run."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import reference
from conftest import tank_scene

import jpbf
from jpbf import native
from jpbf import scene as scene_mod
from jpbf.physics import diagnostics, walls
from jpbf.physics.state import Config
from jpbf.scene import lattice_box

SPACING = 0.02
# The references jitted: a compilation each, not one per operation.
_wall_fraction = jax.jit(walls.wall_fraction, static_argnums=1)
_frame_checks = jax.jit(diagnostics.frame_checks, static_argnums=5)


def _box(dim, high=None):
    """A float64 Config of a box [0, high] (default 0.4 m on every axis), h = 2 spacings."""
    return Config(
        dim=dim,
        iterations=1,
        kernel_radius=2 * SPACING,
        spacing=SPACING,
        domain_min=(0.0,) * dim,
        domain_max=high or (0.4,) * dim,
        dtype="float64",
    )


def _checks(x, static=None):
    """The frame checks of positions x in a 0.4 m box, with a brute-force density."""
    dim = x.shape[1]
    config = _box(dim)
    static = np.zeros(len(x), bool) if static is None else static
    position = jnp.asarray(x)
    d2 = np.sum((x[:, None] - x[None]) ** 2, -1)
    near = (d2 < (2 * SPACING) ** 2) & ~np.eye(len(x), dtype=bool)  # brute-force neighbours
    idx = np.full((len(x), near.sum(1).max()), len(x), np.int32)
    for i, row in enumerate(near):
        idx[i, : row.sum()] = np.flatnonzero(row)
    rho = np.sum(reference.poly6(d2, 2 * SPACING, dim), 1) * 1000.0 / config.lattice.kernel_sum
    rho = rho + 1000.0 * np.asarray(_wall_fraction(position, config)[0])
    return _frame_checks(
        position, jnp.asarray(idx), jnp.asarray(rho), jnp.asarray(~static), 1000.0, config
    )


@pytest.mark.parametrize("dim", [2, 3])
def test_a_rest_lattice_in_a_box_reads_rest_everywhere(dim):
    x = lattice_box([0.0] * dim, [0.2] * dim, SPACING)  # against the low walls, free top
    checks = _checks(x)
    assert float(checks.number_density) == pytest.approx(1.0, abs=1e-12)
    assert float(checks.expansion_mean) == pytest.approx(0.0, abs=1e-12)
    assert float(checks.density_error_max) == pytest.approx(0.0, abs=1e-12)
    # The free faces (high x, y, z) are surface; the rest, walls and corners included, is bulk.
    assert 0.3 < float(checks.bulk_fraction) < 0.9


def test_compacted_and_inflated_fluid_is_seen_and_warned_about():
    x = lattice_box([0.0, 0.0], [0.2, 0.2], SPACING)
    squeezed, stretched = _checks(0.95 * x + 0.0005), _checks(1.05 * x)
    assert float(squeezed.number_density) > 1.05 and float(stretched.number_density) < 0.95
    assert float(stretched.expansion_mean) > 0.05
    lines = diagnostics.warnings({"number_density": [1.0, float(squeezed.number_density)]})
    assert len(lines) == 1 and "compacted" in lines[0]
    lines = diagnostics.warnings(
        {
            "number_density": [1.0, float(stretched.number_density)],
            "expansion_mean": [0.0, float(stretched.expansion_mean)],
        }
    )
    assert len(lines) == 1 and "under-dense" in lines[0]  # one line for both figures
    # Each figure with its own bound, beside it.
    low = 1.0 - diagnostics.NUMBER_DENSITY_TOLERANCE
    assert (
        f"{float(stretched.number_density):.3f} × the rest lattice's (off below {low:.2f})"
        in (lines[0])
    )
    assert f"(off above {diagnostics.EXPANSION_TOLERANCE:.0%})" in lines[0]
    assert (
        len(diagnostics.warnings({"expansion_mean": [0.0, float(stretched.expansion_mean)]})) == 1
    )
    assert (
        diagnostics.warnings(
            {"number_density": [1.0, 1.01], "expansion_mean": [0, 0.01], "leaks": [0, 0]}
        )
        == []
    )


def test_a_thin_film_has_no_bulk_and_no_false_warning():
    x = lattice_box([0.0, 0.0], [0.2, 0.04], SPACING)  # two layers: all within h of the surface
    checks = _checks(x)
    assert float(checks.bulk_fraction) == 0.0 and np.isnan(float(checks.number_density))
    assert diagnostics.warnings({"number_density": [np.nan], "expansion_mean": [np.nan]}) == []


def test_fluid_beside_a_one_layer_static_wall_is_bulk():
    fluid = lattice_box([0.1, 0.0], [0.3, 0.2], SPACING)
    wall = lattice_box([0.08, 0.0], [0.1, 0.3], SPACING)  # one layer, thinner than h
    x = np.concatenate([fluid, wall])
    static = np.arange(len(x)) >= len(fluid)
    checks = _checks(x, static)
    near = _checks(fluid)  # the same fluid without the wall: its left face is surface
    assert float(checks.bulk_fraction) > float(near.bulk_fraction) + 0.05


def test_leak_map_counts_fluid_in_static_regions_and_sealed_pockets():
    config = Config(
        dim=2,
        iterations=1,
        kernel_radius=2 * SPACING,
        spacing=SPACING,
        domain_min=(0.0, 0.0),
        domain_max=(0.4, 0.4),
    )
    floor = lattice_box([0.0, 0.1], [0.4, 0.16], SPACING)  # spans the box: seals y < 0.1 off
    water = lattice_box([0.0, 0.16], [0.4, 0.3], SPACING)
    x = np.concatenate([water, floor])
    static = np.arange(len(x)) >= len(water)
    leak_map = diagnostics.LeakMap.build(x, static, config)
    assert leak_map.count(x) == 0
    moved = x.copy()
    moved[0] = [0.21, 0.05]  # below the floor
    moved[1] = [0.21, 0.13]  # inside the floor's middle layer
    moved[2] = [0.21, 0.155]  # in the floor's top layer: at its surface, not inside it
    assert leak_map.count(moved) == 2
    # Particles whose flags events change are neither walls nor counted.
    unlocked = diagnostics.LeakMap.build(x, static, config, changing=static)
    assert unlocked.count(moved) == 0


def test_run_warns_of_a_leak_in_one_line_and_not_of_an_unlocked_floor(tmp_path):
    leaking = {
        "dim": 2,
        "duration": 0.3,
        "domain": {"min": [0.0, 0.0], "max": [0.3, 0.5], "walls": "projection"},
        "particles": {"spacing": 0.01},
        "static": [
            {"min": [0.0, 0.1], "max": [0.3, 0.13], "name": "floor", "boundary": "particles"}
        ],
        "fluid": [{"min": [0.0, 0.13], "max": [0.3, 0.43]}],
        "solver": {"dt": 0.005, "iterations": 8},
        "output": {"save_every": 10},
    }
    summary = jpbf.run(jpbf.validate(leaking), tmp_path / "leak.h5", progress=False)
    assert any("leaked" in line for line in summary.warnings)  # (it also ends compacted)
    assert all("\n" not in line for line in summary.warnings)
    assert jpbf.read(tmp_path / "leak.h5")["leaks"].max() > 0
    unlock = tank_scene(2, spacing=0.02, depth=0.1, width=0.12, layers=2)
    unlock.update(steps=60, events=[{"t": 0.1, "action": "unlock", "group": "floor"}])
    summary = jpbf.run(jpbf.validate(unlock), tmp_path / "unlock.h5", progress=False)
    assert not any("leaked" in line for line in summary.warnings)
    assert jpbf.read(tmp_path / "unlock.h5")["leaks"].max() == 0


def test_a_wall_one_particle_thick_is_named_unless_a_domain_wall_backs_it():
    def scene(static, walls="boundary", static_mass="lattice"):
        return jpbf.validate(
            {
                "dim": 2,
                "steps": 1,
                "domain": {"min": [0.0, 0.0], "max": [0.6, 0.2], "walls": walls},
                "particles": {"spacing": 0.01, "static_mass": static_mass},
                "fluid": [{"min": [0.1, 0.05], "max": [0.2, 0.15]}],
                "static": static,
            }
        ).data

    interior = {"min": [0.4, 0.0], "max": [0.41, 0.2], "name": "fence", "boundary": "particles"}
    lining = {"min": [0.59, 0.0], "max": [0.6, 0.2], "name": "lining", "boundary": "particles"}
    thick = {"min": [0.4, 0.0], "max": [0.42, 0.2], "name": "wall", "boundary": "particles"}
    implicit = {"min": [0.3, 0.0], "max": [0.31, 0.2], "name": "field"}  # a field has no gaps
    (line,) = scene_mod.thin_walls(scene([interior, lining, thick, implicit]))
    assert "'fence'" in line and "along x" in line
    assert len(scene_mod.thin_walls(scene([lining], walls="projection"))) == 1  # no ghosts behind
    # Akinci masses hold one layer as well as two (docs/solver.md): the remedy is not named
    # as a fault.
    assert scene_mod.thin_walls(scene([interior], static_mass="akinci")) == []
    for name in jpbf.builtin_names():
        assert scene_mod.thin_walls(jpbf.load(name).data) == [], name


def _assert_checks_equal(compiled, pure):
    for name in diagnostics.FrameChecks._fields:
        assert float(getattr(compiled, name)) == pytest.approx(
            float(getattr(pure, name)), rel=1e-10, abs=1e-13
        ), name


@pytest.mark.skipif(not native.available(), reason="native kernels not built")
@pytest.mark.parametrize("dim", [2, 3])
def test_the_compiled_frame_pass_equals_the_pure_density_and_checks(dim):
    """`diagnostics.native_frame` (one compiled pass) against `frame_checks` with a brute-force
    density: a jittered block against the walls of a box narrow enough along x that particles
    reach both of its walls, a static slab and a splash (surface particles) included, float64."""
    rng = np.random.default_rng(dim)
    block = lattice_box([0.0] * dim, [0.06] + [0.2] * (dim - 1), SPACING)
    splash = rng.uniform(0.01, 0.05, (6, dim)) + np.r_[0.0, [0.3] * (dim - 1)]
    x = np.concatenate([block + rng.normal(0, 0.1 * SPACING, block.shape), splash])
    x = np.clip(x, 0.5 * SPACING, None)
    static = np.zeros(len(x), bool)
    static[: len(block) // 5] = True  # the lowest rows: a static slab
    config = _box(dim, (0.07,) + (0.4,) * (dim - 1))
    d2 = np.sum((x[:, None] - x[None]) ** 2, -1)
    near = (d2 < (2 * SPACING) ** 2) & ~np.eye(len(x), dtype=bool)
    idx = np.full((len(x), near.sum(1).max() + 3), len(x), np.int32)  # spare padding slots
    for i, row in enumerate(near):
        idx[i, : row.sum()] = rng.permutation(np.flatnonzero(row))
    mass = np.full(len(x), 1000.0 / config.lattice.kernel_sum)
    position = jnp.asarray(x)
    rho = np.sum(reference.poly6(d2, 2 * SPACING, dim), 1) * mass[0]
    rho = rho + 1000.0 * np.asarray(_wall_fraction(position, config)[0])
    dynamic = jnp.asarray(~static)
    pure = _frame_checks(position, jnp.asarray(idx), jnp.asarray(rho), dynamic, 1000.0, config)
    assert 0.2 < float(pure.bulk_fraction) < 0.9  # both kinds of particle are there
    # On the lists, and finding the neighbours itself (idx None).
    for lists in (jnp.asarray(idx), None):
        native_rho, compiled = jax.jit(diagnostics.native_frame, static_argnums=5)(
            position, lists, jnp.asarray(mass), dynamic, 1000.0, config
        )
        np.testing.assert_allclose(np.asarray(native_rho), rho, rtol=1e-12)
        _assert_checks_equal(compiled, pure)


@pytest.mark.skipif(not native.available(), reason="native kernels not built")
def test_the_compiled_frame_pass_on_two_threads_equals_the_pure_checks():
    """Enough particles (a jittered 2D block of 4 900) for the compiled pass to split over
    two threads and meet at its barrier: the same density and checks as the pure path on the
    same lists (float64)."""
    rng = np.random.default_rng(7)
    x = lattice_box([0.0, 0.0], [0.7, 0.7], 0.01)
    x = np.clip(x + rng.normal(0, 0.001, x.shape), 0.002, None)
    config = dataclasses.replace(
        _box(2, (0.8, 1.0)), kernel_radius=0.02, spacing=0.01, pair_backend="native"
    )
    search = jpbf.physics.neighbors.make_search(config)
    lists = search.allocate(jnp.asarray(x))
    idx = jpbf.physics.neighbors.neighbor_indices(lists)
    mass = jnp.full(len(x), 1000.0 / config.lattice.kernel_sum)
    dynamic = jnp.ones(len(x), bool)
    state = jpbf.physics.state.State(
        position=jnp.asarray(x), velocity=jnp.zeros_like(jnp.asarray(x)), mass=mass, static=~dynamic
    )
    density = jax.jit(jpbf.physics.solver.frame_density, static_argnums=(2, 3, 4))
    rho, _ = density(state, lists, config, search, 1000.0)
    pure = _frame_checks(jnp.asarray(x), idx, rho, dynamic, 1000.0, config)
    assert 0.5 < float(pure.bulk_fraction) < 1
    for lists in (idx, None):  # on the lists, and finding the neighbours itself
        native_rho, compiled = diagnostics.native_frame(
            jnp.asarray(x), lists, mass, dynamic, 1000.0, config
        )
        np.testing.assert_allclose(np.asarray(native_rho), np.asarray(rho), rtol=1e-12)
        _assert_checks_equal(compiled, pure)


@pytest.mark.float32
@pytest.mark.skipif(not native.available(), reason="native kernels not built")
def test_the_frame_pass_that_searches_is_the_pass_on_the_native_lists_to_the_bit():
    """A frame's pass finds its neighbours itself on the native search's grid and in its
    order: in float32, on two threads, every output equals the pass on the native search's
    lists bit for bit; and where those lists are too short (they overflow and lose
    neighbours), it still has them all."""
    rng = np.random.default_rng(11)
    x = lattice_box([0.0, 0.0, 0.0], [0.3, 0.3, 0.3], 0.015)  # 8 000 particles
    x = np.clip(x + rng.normal(0, 0.002, x.shape), 0.002, None).astype(np.float32)
    config = dataclasses.replace(
        _box(3, (0.4, 0.4, 0.4)),
        kernel_radius=0.03,
        spacing=0.015,
        pair_backend="native",
        neighbor_backend="native",
        dtype="float32",
    )
    position = jnp.asarray(x)
    mass = jnp.full(len(x), 1000.0 / config.lattice.kernel_sum, jnp.float32)
    dynamic = jnp.asarray(rng.uniform(size=len(x)) > 0.1)
    search = jpbf.physics.neighbors.make_search(config)
    full = jpbf.physics.neighbors.neighbor_indices(search.allocate(position))
    short = search.update(search.allocate(position, 4), position)
    assert bool(jpbf.physics.neighbors.overflowed(short))

    def frame(lists):
        sums = jax.jit(diagnostics.native_frame, static_argnums=5)(
            position, lists, mass, dynamic, 1000.0, config
        )
        return jax.tree_util.tree_leaves(sums)

    searched, on_lists = frame(None), frame(full)
    for a, b in zip(searched, on_lists):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    assert float(np.std(np.asarray(searched[0]))) > 1.0  # densities differ: a jittered block
    truncated = frame(jpbf.physics.neighbors.neighbor_indices(short))
    assert float(np.max(np.abs(np.asarray(truncated[0]) - np.asarray(searched[0])))) > 10.0
