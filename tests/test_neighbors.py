import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jpbf.physics import neighbors as nbr
from jpbf.physics.state import Config

H = 0.05
BACKENDS = ["grid", "jax_md"]
# Under pytest-xdist these tests and test_solver's stay on one worker: jax-md (seconds to
# import) and the grid search's first compilations are paid for once.
pytestmark = pytest.mark.xdist_group("neighbour_lists")


def _config(dim, backend, dtype="float64"):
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


def _brute_force(x, h):
    d = np.sqrt(np.sum((x[:, None] - x[None]) ** 2, axis=-1))
    return [set(np.flatnonzero((d[i] < h) & (np.arange(len(x)) != i))) for i in range(len(x))]


def _as_sets(idx, n):
    return [set(int(j) for j in row if j < n) for row in np.asarray(idx)]


def _points(dim, n, seed):
    rng = np.random.default_rng(seed)
    x = rng.uniform(-0.2, 0.3, (n, dim))
    x[:10] = rng.choice([-0.2, 0.3], (10, dim))  # some exactly on the domain's faces
    x[10:13] = x[13]  # and a few coincident
    return x


# jax-md (the reference backend, through the same wrapper in either dimension) in 3D by
# default and in 2D in make test-slow; the grid backend in both.
@pytest.mark.parametrize(
    "dim, backend",
    [
        pytest.param(2, "grid", id="2-grid"),
        pytest.param(3, "grid", id="3-grid"),
        pytest.param(2, "jax_md", id="2-jax_md", marks=pytest.mark.slow),
        pytest.param(3, "jax_md", id="3-jax_md"),
    ],
)
def test_neighbor_list_equals_brute_force(dim, backend):
    x = _points(dim, 700 if dim == 3 else 400, seed=dim)
    search = nbr.make_search(_config(dim, backend))
    neighbors = search.allocate(jnp.asarray(x))
    assert not bool(nbr.overflowed(neighbors))
    assert _as_sets(nbr.neighbor_indices(neighbors), len(x)) == _brute_force(x, H)
    # The jitted update on other positions agrees too (capacities with room to spare).
    y = _points(dim, len(x), seed=10 + dim)
    roomy = search.allocate(
        jnp.asarray(x),
        capacity=2 * nbr.capacity(neighbors),
        cell_capacity=2 * nbr.cell_capacity(neighbors),
    )
    updated = jax.jit(search.update)(roomy, jnp.asarray(y))
    assert not bool(nbr.overflowed(updated))
    assert _as_sets(nbr.neighbor_indices(updated), len(y)) == _brute_force(y, H)


@pytest.mark.float32
def test_grid_and_jax_md_agree_in_float32():
    x = jnp.asarray(_points(3, 900, seed=7), jnp.float32)
    sets = []
    for backend in BACKENDS:
        search = nbr.make_search(_config(3, backend, "float32"))
        sets.append(_as_sets(nbr.neighbor_indices(search.allocate(x)), len(x)))
    assert sets[0] == sets[1]


@pytest.mark.parametrize("backend", BACKENDS)
def test_overflow_is_flagged_and_grow_repairs_it(backend):
    dim = 2
    x = _points(dim, 300, seed=3)
    search = nbr.make_search(_config(dim, backend))
    neighbors = search.allocate(jnp.asarray(x))
    # Pack everything into a small corner: far more neighbours than allocated.
    dense = jnp.asarray(-0.2 + 0.25 * (x + 0.2))
    packed = jax.jit(search.update)(neighbors, dense)
    assert bool(nbr.overflowed(packed))
    grown, failed = neighbors, packed
    for _ in range(12):
        grown = search.grow(grown, dense, failed=failed)
        failed = search.update(grown, dense)
        if not bool(nbr.overflowed(failed)):
            break
    assert not bool(nbr.overflowed(failed))
    assert nbr.capacity(failed) > nbr.capacity(neighbors)
    assert _as_sets(nbr.neighbor_indices(failed), len(x)) == _brute_force(np.asarray(dense), H)


@pytest.mark.parametrize("backend", BACKENDS)
def test_overflow_flag_is_sticky(backend):
    x = _points(2, 300, seed=4)
    search = nbr.make_search(_config(2, backend))
    neighbors = search.allocate(jnp.asarray(x))
    packed = search.update(neighbors, jnp.asarray(-0.2 + 0.25 * (x + 0.2)))
    relaxed = search.update(packed, jnp.asarray(x))
    assert bool(nbr.overflowed(packed)) and bool(nbr.overflowed(relaxed))


@pytest.mark.parametrize("backend", BACKENDS)
def test_requested_capacities_are_kept(backend):
    x = jnp.asarray(_points(3, 200, seed=5))
    search = nbr.make_search(_config(3, backend))
    neighbors = search.allocate(x, capacity=37, cell_capacity=21)
    assert nbr.capacity(neighbors) == 37 and nbr.cell_capacity(neighbors) == 21
    assert not bool(nbr.overflowed(neighbors))
    # The resized list is filled in at once (not left as padding until the next update).
    assert _as_sets(nbr.neighbor_indices(neighbors), len(x)) == _brute_force(np.asarray(x), H)
    assert nbr.capacity(search.update(neighbors, x * 0.9)) == 37


def _native_build_possible() -> bool:
    """Whether this machine can build the compiled kernels: a C++ compiler and jaxlib's XLA
    FFI headers (what setup.py needs)."""
    import importlib.util
    import shutil
    import sysconfig
    from pathlib import Path

    compiler = (sysconfig.get_config_var("CXX") or "c++").split()[0]
    spec = importlib.util.find_spec("jaxlib")
    if spec is None or not spec.submodule_search_locations:
        return False
    headers = Path(list(spec.submodule_search_locations)[0]) / "include/xla/ffi/api/ffi.h"
    return bool(shutil.which(compiler) or shutil.which("c++")) and headers.is_file()


def test_the_compiled_kernels_are_the_cpu_default_where_required():
    # Wherever the kernels can be built (a C++ compiler and jaxlib's headers), or must be
    # (JPBF_REQUIRE_NATIVE=1, as .ci/run sets), a failed build fails here, instead of every
    # native test skipping while `auto` falls back to pure JAX.
    import os

    from jpbf import native
    from jpbf.physics import solver

    if os.environ.get("JPBF_REQUIRE_NATIVE") != "1" and not _native_build_possible():
        pytest.skip("no C++ compiler or jaxlib headers here: the kernels cannot be built")
    assert native.available(), native.unavailable_reason()
    assert solver.resolve_pair_backend("auto", "cpu") == "native"
    assert nbr.resolve_backend("auto", "cpu") == "native"
    # A failed AVX2 build would leave only the build for every CPU: on a CPU with AVX2, the
    # AVX2 build is the one that runs.
    if native._cpu_has_avx2(native.library_path("baseline")):
        assert native.build() == "avx2", native.library_path("avx2")
