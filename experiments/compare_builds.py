"""Two or more builds of jpbf's native library, timed against each other in one process.

    python experiments/compare_builds.py SPACING LIB.so [LIB.so ...] [--repeats 20]
                                         [--target passes|vjp|search|xsph|xsph-vjp|frame]
                                         [--capacity K]

Build each variant of jpbf/native/*.cc to its own shared object, e.g.

    g++ -O3 -std=c++17 -pthread -fno-math-errno -fno-trapping-math -shared -fPIC \\
        -isystem "$(python -c 'import jax; print(jax.ffi.include_dir())')" \\
        jpbf/native/{neighbors,passes,passes_vjp,xsph,frame,fields}.cc -o /tmp/variant.so

(add `-mavx2 -ffp-contract=off` for a variant of the AVX2 build jpbf loads where the CPU
has AVX2; `jpbf.native.library_path("baseline"|"avx2")` gives the installed ones).

Each library's target is registered under its own name and called through jpbf.native's own
wrapper, with the attributes the solver passes (boundary walls included), on the same input:
the benchmark block at SPACING, compressed 2 % and jittered so that the constraint acts,
float32. `passes` is the 4 density iterations (s_corr on); `vjp` their compiled VJP, on the
residuals the first library's forward call kept and one random cotangent; `search` the
neighbour search; `xsph` XSPH on random velocities, `xsph-vjp` its VJP (the positions'
cotangent); `frame` a frame's checks on the neighbours the pass finds itself (the density
returned). The lists have the solver's capacity, or --capacity slots a row. (`vjp` passes
the VJP's `mass_cotangent` and `params_cotangent` attributes, which a library built from
sources older than them does not take.) The calls are
interleaved so that every variant sees the same machine load. Prints the largest difference
between the variants' outputs (0 for a change that only reorganises the arithmetic; float32
sums in another order differ by a few ulps) and each one's min and median ms. This is how
the changes listed in docs/performance.md were measured: the machine's drift between
processes is as large as most of them.
"""

import argparse
import contextlib
import ctypes
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

sys.path.insert(0, str(Path(__file__).parent))
from bench_step import tank_scene  # noqa: E402

import jpbf  # noqa: E402
from jpbf import native
from jpbf.physics import diagnostics, solver  # noqa: E402
from jpbf.physics import neighbors as nbr  # noqa: E402

# Which library symbol each target's jpbf.native wrapper calls, by the module's name for it.
SYMBOLS = {
    "TARGET": "JpbfNeighbors",
    "DENSITY_TARGET": "JpbfDensitySolve",
    "DENSITY_RESIDUALS_TARGET": "JpbfDensitySolveResiduals",
    "DENSITY_VJP_TARGET": "JpbfDensitySolveVjp",
    "XSPH_TARGET": "JpbfXsph",
    "XSPH_VJP_TARGET": "JpbfXsphVjp",
    "FRAME_SEARCH_TARGET": "JpbfFrameSearch",
}


@contextlib.contextmanager
def library_targets(library, k):
    """jpbf.native's wrappers pointed at `library`'s targets while inside (traced there)."""
    saved = {name: getattr(native, name) for name in SYMBOLS}
    for name, symbol in SYMBOLS.items():
        if not hasattr(library, symbol):  # an older build: this target stays jpbf's own
            continue
        registered = f"compare_{k}_{symbol}"
        capsule = jax.ffi.pycapsule(getattr(library, symbol))
        jax.ffi.register_ffi_target(registered, capsule, platform="cpu")
        setattr(native, name, registered)
    try:
        yield
    finally:
        for name, value in saved.items():
            setattr(native, name, value)


def main():
    parser = argparse.ArgumentParser()
    parser.add_argument("spacing", type=float)
    parser.add_argument("libraries", nargs="+")
    parser.add_argument("--repeats", type=int, default=20)
    parser.add_argument(
        "--target",
        choices=["passes", "vjp", "search", "xsph", "xsph-vjp", "frame"],
        default="passes",
    )
    parser.add_argument("--capacity", type=int, help="slots a row (default: the solver's)")
    args = parser.parse_args()
    built = jpbf.build(tank_scene(args.spacing), dtype="float32")
    config, state = built.config, built.state
    rng = np.random.default_rng(0)
    x = (
        np.asarray(state.position) * 0.98
        + rng.uniform(-0.1, 0.1, state.position.shape) * args.spacing
    )
    x = jnp.asarray(x, jnp.float32)
    search = jpbf.Simulator(config).search
    lists = search.allocate(x, args.capacity)
    idx = nbr.neighbor_indices(lists)
    params = solver._native_params(built.params, config, jnp.float32)
    dynamic = jnp.ones(state.mass.shape, jnp.int8)
    keywords = solver._native_solve_keywords(config)
    cotangent = jnp.asarray(rng.normal(size=x.shape), jnp.float32)

    kept = []  # the first library's residuals, for every library's VJP

    def passes():
        return native.density_solve(x, idx, state.mass, dynamic, params, **keywords)

    def vjp():
        return native.density_solve_vjp(
            idx, state.mass, dynamic, params, cotangent, kept[0], **keywords
        )[0]

    def neighbours():
        return search.update(lists, x).idx

    velocity = jnp.asarray(rng.normal(size=x.shape), jnp.float32)
    coefficients = jnp.asarray([1000.0, 0.01], jnp.float32)

    def xsph():
        return native.xsph(
            x, velocity, idx, state.mass, dynamic, coefficients, h=config.kernel_radius
        )

    def xsph_vjp():
        return native.xsph_vjp(
            x, velocity, idx, state.mass, dynamic, coefficients, cotangent, h=config.kernel_radius
        )[0]

    def frame():  # the frame pass that finds its own neighbours: ρ with the walls
        return diagnostics.native_frame(x, None, state.mass, dynamic, 1000.0, config)[0]

    def residuals():
        return native.density_solve_residuals(x, idx, state.mass, dynamic, params, **keywords)[1]

    target = {
        "passes": passes,
        "vjp": vjp,
        "search": neighbours,
        "xsph": xsph,
        "xsph-vjp": xsph_vjp,
        "frame": frame,
    }[args.target]
    calls = []
    for k, path in enumerate(args.libraries):
        library = ctypes.cdll.LoadLibrary(str(Path(path).resolve()))
        with library_targets(library, k):  # traced while the targets are this library's
            if not kept:
                kept.append(jax.jit(residuals)())

            def call():  # a new function each time: jit caches traces by function
                return target()

            calls.append(jax.jit(call).lower().compile())
    outputs = [jax.block_until_ready(f()) for f in calls]
    difference = max(
        float(jnp.max(jnp.abs(o.astype(jnp.float32) - outputs[0].astype(jnp.float32))))
        for o in outputs
    )
    print(
        f"{state.n_particles} particles, {args.target}; largest difference between the "
        f"variants' outputs: {difference:.3g}"
    )
    times = [[] for _ in calls]
    for _ in range(args.repeats):
        for k, f in enumerate(calls):
            t0 = time.perf_counter()
            jax.block_until_ready(f())
            times[k].append(1000 * (time.perf_counter() - t0))
    for path, t in zip(args.libraries, times):
        print(f"{path}: min {min(t):.2f} ms, median {np.median(t):.2f} ms")


if __name__ == "__main__":
    main()
