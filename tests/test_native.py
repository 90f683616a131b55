"""The compiled (`native`) neighbour search against brute force, jax-md and the grid backend;
its overflow repair, vmap and gradients through a rollout that uses it."""

import dataclasses
import os
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import box_scene
from test_neighbors import H, _as_sets, _points

import jpbf
from jpbf import native
from jpbf.physics import neighbors as nbr
from jpbf.physics.state import Config

if not native.available():
    print(f"native neighbour search unavailable: {native.unavailable_reason()}")
pytestmark = pytest.mark.skipif(not native.available(), reason=str(native.unavailable_reason()))


def _config(dim, backend="native", dtype="float64"):
    return Config(
        dim=dim,
        iterations=1,
        kernel_radius=H,
        spacing=H / 2,
        domain_min=(-0.2,) * dim,
        domain_max=(0.3,) * dim,
        dtype=dtype,
        neighbor_backend=backend,
    )


def _hard_points(dim, n, seed, dtype):
    """Random points plus ones on the domain's faces, coincident, on cell borders and outside."""
    x = _points(dim, n, seed)
    rng = np.random.default_rng(seed)
    # On the borders of the native search's cells (about h/2) and of cells of h.
    border = np.concatenate(
        [
            rng.integers(0, counts + 1, (20, dim)) * size - 0.2
            for counts, size in (nbr.native_cell_grid(_config(dim)), nbr._cell_grid(_config(dim)))
        ]
    )
    outside = rng.uniform(-0.3, 0.4, (20, dim))
    return np.concatenate([x, border, outside]).astype(dtype)


def _brute_force_in(x, h):
    """Brute force in x's own precision, summing squares in the backends' order."""
    h2 = x.dtype.type(h * h)
    d2 = sum((x[:, None, d] - x[None, :, d]) ** 2 for d in range(x.shape[1]))
    return [set(np.flatnonzero((d2[i] < h2) & (np.arange(len(x)) != i))) for i in range(len(x))]


@pytest.mark.parametrize("dtype", ["float32", "float64"])
@pytest.mark.parametrize("dim", [2, 3])
def test_native_equals_brute_force(dim, dtype):
    x = _hard_points(dim, 600 if dim == 3 else 400, seed=dim, dtype=dtype)
    search = nbr.make_search(_config(dim, dtype=dtype))
    neighbors = search.allocate(jnp.asarray(x))
    assert neighbors.idx.dtype == jnp.int32 and not bool(nbr.overflowed(neighbors))
    assert _as_sets(nbr.neighbor_indices(neighbors), len(x)) == _brute_force_in(x, H)
    # K is what the densest particle needs, times the slack.
    most = max(len(s) for s in _brute_force_in(x, H))
    assert nbr.capacity(neighbors) == int(np.ceil(1.25 * most))


def _in_cell_order(x, config):
    """Each particle's position in the native grid's order: by linear cell (x fastest, cells
    clamped to the grid as the library clamps them), then by index."""
    counts, size = nbr.native_cell_grid(config)
    cell = np.floor((x.astype(np.float64) - np.asarray(config.domain_min)) / np.asarray(size))
    cell = np.clip(np.nan_to_num(cell, nan=0.0), 0, np.asarray(counts) - 1).astype(np.int64)
    linear = cell[:, 0] + counts[0] * (cell[:, 1] + counts[1] * cell[:, 2])
    rank = np.empty(len(x), np.int64)
    rank[np.lexsort((np.arange(len(x)), linear))] = np.arange(len(x))
    return rank


@pytest.mark.float32
def test_native_rows_list_neighbours_in_cell_order_and_truncate_to_their_first_k():
    """Each pair is tested once and written to both rows; the rows are still each particle's
    neighbours in the grid's order (what the frame pass, which searches for itself, relies
    on), on two workers, and a list too short for them keeps each row's first K and reports
    the true count."""
    config = _config(3, dtype="float32")
    x = _hard_points(3, 5000, seed=5, dtype="float32")
    n = len(x)
    rank = _in_cell_order(x, config)
    h2 = np.float32(H * H)
    expected = []
    for i in range(n):  # brute force, summing squares in the backends' order
        d2 = sum((x[i, d] - x[:, d]) ** 2 for d in range(3))
        hits = np.flatnonzero((d2 < h2) & (np.arange(n) != i))
        expected.append(hits[np.argsort(rank[hits])])
    most = max(len(e) for e in expected)
    search = nbr.make_search(config)
    for k in (most, most // 2):
        lists = search.allocate(jnp.asarray(x), capacity=k)
        idx = np.asarray(lists.idx)
        assert bool(lists.overflowed) == (k < most) and int(lists.max_count) == most
        for i in range(n):
            kept = expected[i][:k]
            np.testing.assert_array_equal(idx[i, : len(kept)], kept)
            assert np.all(idx[i, len(kept) :] == n)


@pytest.mark.float32
def test_native_calls_at_once_from_two_threads_equal_one_call_alone():
    """The compiled calls share a pool of helper threads; a call made while another holds it
    runs on threads of its own. Two Python threads searching at once (the computation runs
    without the GIL), each above the size that uses two workers, get the rows of one search."""
    import threading

    x = _hard_points(3, 6000, seed=7, dtype="float32")
    search = nbr.make_search(_config(3, dtype="float32"))
    lists = search.allocate(jnp.asarray(x))
    update = jax.jit(search.update)
    alone = np.asarray(update(lists, jnp.asarray(x)).idx)
    rows = [[], []]

    def searches(k):
        for _ in range(20):
            rows[k].append(np.asarray(update(lists, jnp.asarray(x)).idx))

    threads = [threading.Thread(target=searches, args=(k,)) for k in range(2)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(timeout=120)
    assert not any(t.is_alive() for t in threads)
    assert [len(r) for r in rows] == [20, 20]
    for idx in rows[0] + rows[1]:
        np.testing.assert_array_equal(idx, alone)


def test_scratch_released_after_every_call_gives_the_same_rows(tmp_path):
    """The kernels' scratch is borrowed from a capped process-wide pool: with the cap at 0
    (JPBF_NATIVE_SCRATCH_MB=0) every buffer is released when its call ends and allocated
    afresh by the next, and the rows are the same as with buffers reused."""
    import subprocess
    import sys

    x = _hard_points(3, 6000, seed=7, dtype="float64")
    search = nbr.make_search(_config(3, dtype="float64"))
    update = jax.jit(search.update)
    lists = search.allocate(jnp.asarray(x))
    reused = [np.asarray(update(lists, jnp.asarray(x)).idx) for _ in range(2)]
    np.save(tmp_path / "x.npy", x)
    script = (
        "import sys, numpy as np, jax; jax.config.update('jax_enable_x64', True)\n"
        "sys.path.insert(0, sys.argv[2])\n"
        "import jax.numpy as jnp, test_native as t\n"
        "from jpbf.physics import neighbors as nbr\n"
        "x = np.load(sys.argv[1] + '/x.npy')\n"
        "search = nbr.make_search(t._config(3, dtype='float64'))\n"
        "lists = search.allocate(jnp.asarray(x))\n"
        "rows = [np.asarray(jax.jit(search.update)(lists, jnp.asarray(x)).idx) for _ in range(2)]\n"
        "np.save(sys.argv[1] + '/rows.npy', np.stack(rows))\n"
    )
    env = {**os.environ, "JPBF_NATIVE_SCRATCH_MB": "0"}
    done = subprocess.run(
        [sys.executable, "-c", script, str(tmp_path), str(Path(__file__).parent)],
        env=env,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert done.returncode == 0, done.stderr[-2000:]
    released = np.load(tmp_path / "rows.npy")
    for rows in (*released, reused[1]):
        np.testing.assert_array_equal(rows, reused[0])


@pytest.mark.float32
@pytest.mark.parametrize("per_radius", [2, 3, 4])
def test_native_equals_brute_force_on_finer_cells(per_radius, monkeypatch):
    """The library reads the cells each particle's reach touches, whatever their size (at
    h/4, up to 100 rows of cells, more than the 64 it keeps on the stack)."""
    monkeypatch.setattr(nbr, "_NATIVE_CELLS_PER_RADIUS", per_radius)
    x = _hard_points(3, 500, seed=11, dtype="float32")
    counts, size = nbr.native_cell_grid(_config(3))
    assert np.all(size < H / (per_radius - 0.5))
    border = np.random.default_rng(2).integers(0, counts + 1, (30, 3)) * size - 0.2
    x = np.concatenate([x, border.astype(np.float32)])
    neighbors = nbr.make_search(_config(3, dtype="float32")).allocate(jnp.asarray(x))
    assert _as_sets(nbr.neighbor_indices(neighbors), len(x)) == _brute_force_in(x, H)


@pytest.mark.parametrize("dtype", ["float32", "float64"])
def test_native_cut_off_is_strict_at_exactly_h(dtype):
    """Pairs at exactly h are not neighbours, as in every backend: on a lattice of h/4 with h
    a power of two every distance is exact, and many pairs lie on the cut-off (the runs of
    candidates have every length, so every block and remainder of them is tried)."""
    h = 2.0**-4
    axis = np.arange(-0.2, 0.3, h / 4)
    x = np.stack(np.meshgrid(axis, axis[:9], axis[:7], indexing="ij"), -1).reshape(-1, 3)
    x = (np.round(x / (h / 4)) * (h / 4)).astype(dtype)
    config = dataclasses.replace(_config(3, dtype=dtype), kernel_radius=h, spacing=h / 2)
    neighbors = nbr.make_search(config).allocate(jnp.asarray(x))
    expected = _brute_force_in(x, h)
    d2 = np.sum((x[0] - x) ** 2, axis=1)
    assert np.any(d2 == np.asarray(h * h, dtype))  # the lattice has pairs on the cut-off
    assert _as_sets(nbr.neighbor_indices(neighbors), len(x)) == expected


@pytest.mark.float32
@pytest.mark.slow  # 18 s; the grid against jax-md runs by default in test_neighbors
def test_native_grid_and_jax_md_agree_in_float32():
    x = jnp.asarray(_hard_points(3, 400, seed=7, dtype="float32"))
    sets = [
        _as_sets(
            nbr.neighbor_indices(nbr.make_search(_config(3, b, "float32")).allocate(x)), len(x)
        )
        for b in ("native", "grid", "jax_md")
    ]
    assert sets[0] == sets[1] == sets[2]


def test_overflow_is_flagged_sticky_and_grow_sizes_from_the_failure():
    x = _points(2, 300, seed=3)
    search = nbr.make_search(_config(2))
    neighbors = search.allocate(jnp.asarray(x))
    dense = jnp.asarray(-0.2 + 0.25 * (x + 0.2))
    packed = jax.jit(search.update)(neighbors, dense)
    assert bool(nbr.overflowed(packed))
    assert bool(nbr.overflowed(search.update(packed, jnp.asarray(x))))  # sticky
    grown = search.grow(neighbors, dense, failed=packed)
    repaired = search.update(grown, dense)
    assert not bool(nbr.overflowed(repaired))  # one repair: K comes from the failed count
    assert _as_sets(repaired.idx, len(x)) == _brute_force_in(np.asarray(dense), H)


@pytest.fixture(scope="module")
def drop2d():
    scene = jpbf.validate(
        box_scene(2, solver={"neighbor_backend": "native"})
        | {
            "fluid": [
                {"min": [0.0, 0.0], "max": [0.6, 0.08]},
                {"min": [0.25, 0.2], "max": [0.35, 0.3]},
            ],
        }
    )
    return jpbf.build(scene, dtype="float64")


def test_overflow_is_repaired_through_a_rollout(drop2d):
    built = drop2d
    sim = jpbf.simulator_for(built.config)
    assert isinstance(sim.search, nbr.NativeSearch)
    ample = list(sim.frames(built.params, built.state, 30, 10))
    tiny = sim.allocate(built.state, capacity=3)
    repaired = list(sim.frames(built.params, built.state, 30, 10, neighbors=tiny))
    assert sum(f.reallocations for f in repaired) >= 1
    assert repaired[-1].neighbor_capacity > 3
    np.testing.assert_allclose(repaired[-1].state.position, ample[-1].state.position, atol=1e-12)


def test_vmap_over_positions_equals_each_member():
    x = _hard_points(3, 500, seed=11, dtype="float64")
    search = nbr.make_search(_config(3))
    neighbors = search.allocate(jnp.asarray(x))
    rng = np.random.default_rng(0)
    batch = jnp.asarray(np.stack([x, x + rng.normal(0, 0.01, x.shape), 0.3 * x]))
    batched = jax.jit(jax.vmap(search.update, in_axes=(None, 0)))(neighbors, batch)
    assert batched.idx.shape == (3,) + neighbors.idx.shape
    for member in range(3):
        alone = search.update(neighbors, batch[member])
        np.testing.assert_array_equal(batched.idx[member], alone.idx)
        assert bool(batched.overflowed[member]) == bool(alone.overflowed)
    assert bool(batched.overflowed[2]) and not bool(batched.overflowed[0])  # per member


def test_vmapped_rollout_equals_each_member(drop2d):
    built = drop2d
    sim = jpbf.simulator_for(built.config)
    neighbors = sim.allocate(built.state, capacity=2 * nbr.capacity(sim.allocate(built.state)))
    speeds = jnp.asarray([0.0, 0.3])
    run = jax.jit(
        lambda v: sim.rollout(
            built.params,
            dataclasses.replace(built.state, velocity=built.state.velocity + v),
            neighbors,
            4,
            checkpoint=None,
        )
    )
    finals, nbrs = jax.vmap(run)(speeds)
    assert not bool(jnp.any(nbrs.overflowed))
    for member, v in enumerate(speeds):
        np.testing.assert_allclose(finals.position[member], run(v)[0].position, atol=1e-12)


def test_gradient_through_a_step_equals_the_grid_backend():
    """jax.grad through the search call (no derivative rule: positions are stop_gradient'ed)
    and the step on its list: the same as with the grid backend."""
    raw = box_scene(2, spacing=0.04, physics={"viscosity": 0.02})
    grads = []
    for backend in ("native", "grid"):
        raw["solver"]["neighbor_backend"] = backend
        built = jpbf.build(jpbf.validate(raw), dtype="float64")
        sim = jpbf.Simulator(built.config)
        neighbors = sim.allocate(built.state, capacity=built.state.n_particles - 1)

        def loss(params, position):
            start = dataclasses.replace(built.state, position=position)
            final, _ = sim.step(params, start, neighbors)
            return jnp.sum(final.position[:, 1] ** 2) + jnp.sum(final.velocity**2)

        # Compressed by 3 %: on the seeding lattice C = ρ/ρ0 − 1 is 0 up to rounding, where
        # the unilateral max(C, 0) has its kink, and the rest-density gradient would depend on
        # the (backend-specific) order of each particle's neighbour sum.
        start = 0.97 * built.state.position
        grads.append(jax.jit(jax.grad(loss, argnums=(0, 1)))(built.params, start))
    for native_grad, grid_grad in zip(
        jax.tree_util.tree_leaves(grads[0]), jax.tree_util.tree_leaves(grads[1])
    ):
        assert np.all(np.isfinite(native_grad))
        np.testing.assert_allclose(native_grad, grid_grad, rtol=1e-9, atol=1e-12)


@pytest.mark.slow
def test_gradient_through_a_rollout_equals_the_grid_backend():
    raw = box_scene(2, spacing=0.04, physics={"viscosity": 0.02})
    grads = []
    for backend in ("native", "grid"):
        raw["solver"]["neighbor_backend"] = backend
        built = jpbf.build(jpbf.validate(raw), dtype="float64")
        sim = jpbf.Simulator(built.config)
        # Room for every pair (a few dozen particles): no overflow, and no host loop to compile.
        neighbors = sim.allocate(built.state, capacity=built.state.n_particles - 1)

        def loss(params, velocity):
            # Compressed by 3 %, off the kink of max(C, 0) (as in the one-step test above).
            start = dataclasses.replace(
                built.state, velocity=velocity, position=0.97 * built.state.position
            )
            final, nbrs = sim.rollout(params, start, neighbors, 4, checkpoint=None)
            return jnp.sum(final.position[:, 1] ** 2) + jnp.sum(final.velocity**2), nbrs

        (g_params, g_velocity), nbrs = jax.jit(jax.grad(loss, argnums=(0, 1), has_aux=True))(
            built.params, built.state.velocity
        )
        assert not bool(nbr.overflowed(nbrs))
        grads.append((g_params.viscosity, g_params.relaxation, g_velocity))
    for native_grad, grid_grad in zip(*grads):
        assert np.all(np.isfinite(native_grad)) and np.any(native_grad != 0)
        np.testing.assert_allclose(native_grad, grid_grad, rtol=1e-7, atol=1e-12)


def test_auto_prefers_native_on_cpu_and_explicit_choices_fail_clearly(monkeypatch):
    assert nbr.resolve_backend("auto", "cpu") == "native"
    assert nbr.resolve_backend("auto", "gpu") == "grid"
    with pytest.raises(ValueError, match="CPU only"):
        nbr.resolve_backend("native", "gpu")
    with pytest.raises(ValueError, match="unknown neighbour backend"):
        nbr.resolve_backend("octree", "cpu")
    monkeypatch.setattr(native, "library_path", lambda build="baseline": None)
    reason, _ = native._load_build.__wrapped__()  # a checkout without the built library
    assert "not built" in reason
    monkeypatch.setattr(native, "available", lambda: False)
    monkeypatch.setattr(native, "unavailable_reason", lambda: reason)
    assert nbr.resolve_backend("auto", "cpu") == "grid"
    with pytest.raises(RuntimeError, match="not built"):
        nbr.resolve_backend("native", "cpu")
