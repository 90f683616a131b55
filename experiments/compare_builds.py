"""Two or more builds of jpbf's native library, timed against each other in one process.

    python experiments/compare_builds.py SPACING LIB.so [LIB.so ...] [--repeats 20] [--vjp]

Build each variant of jpbf/native/*.cc to its own shared object, e.g.

    g++ -O3 -std=c++17 -pthread -fno-math-errno -shared -fPIC \\
        -isystem "$(python -c 'import jax; print(jax.ffi.include_dir())')" \\
        jpbf/native/neighbors.cc jpbf/native/pairs.cc -o /tmp/variant.so

Each library's density-iteration target is registered under its own name and called on the
same input (the benchmark block at SPACING, compressed 2 % and jittered so the constraint acts,
4 iterations, s_corr on, float32), the calls interleaved so that every variant sees the same
machine load. Prints the largest difference between the variants' outputs (0 for a change that
only reorganises the arithmetic) and each one's min and median ms. With --vjp the same for the
compiled VJP of those passes (each library's own `JpbfDensitySolveVjp`, on the residuals the
first library's forward call kept, and one cotangent). This is how the changes
listed in docs/performance.md were measured: the machine's drift between processes is
as large as most of them.
"""

import argparse
import ctypes
import dataclasses
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

sys.path.insert(0, str(Path(__file__).parent))
from bench_step import tank_scene  # noqa: E402

import jpbf  # noqa: E402
from jpbf import native, solver  # noqa: E402


def main():
    parser = argparse.ArgumentParser()
    parser.add_argument("spacing", type=float)
    parser.add_argument("libraries", nargs="+")
    parser.add_argument("--repeats", type=int, default=20)
    parser.add_argument("--vjp", action="store_true", help="time the compiled VJP instead")
    args = parser.parse_args()
    built = jpbf.build(tank_scene(args.spacing), dtype="float32")
    config, state = built.config, built.state
    rng = np.random.default_rng(0)
    x = (
        np.asarray(state.position) * 0.98
        + rng.uniform(-0.1, 0.1, state.position.shape) * args.spacing
    )
    state = dataclasses.replace(state, position=jnp.asarray(x, jnp.float32))
    idx = jpbf.Simulator(config).allocate(state).idx
    params = solver._native_params(built.params, config, jnp.float32)
    dynamic = jnp.ones(state.mass.shape, jnp.int8)
    # The attributes the solver passes (boundary walls included), as jpbf.native binds them.
    attributes = native._solve_attributes(**solver._native_solve_keywords(config))
    calls = []
    for k, path in enumerate(args.libraries):
        library = ctypes.cdll.LoadLibrary(str(Path(path).resolve()))
        target = library.JpbfDensitySolveVjp if args.vjp else library.JpbfDensitySolve
        jax.ffi.register_ffi_target(f"compare_{k}", jax.ffi.pycapsule(target), platform="cpu")
        if not args.vjp:
            call = jax.ffi.ffi_call(
                f"compare_{k}", jax.ShapeDtypeStruct(state.position.shape, jnp.float32)
            )
            calls.append(
                jax.jit(
                    lambda x, call=call: call(x, idx, state.mass, dynamic, params, **attributes)
                )
            )
            continue
        if k == 0:
            jax.ffi.register_ffi_target(
                "compare_kept", jax.ffi.pycapsule(library.JpbfDensitySolveResiduals), platform="cpu"
            )
            keywords = solver._native_solve_keywords(config)
            native.DENSITY_RESIDUALS_TARGET, saved = "compare_kept", native.DENSITY_RESIDUALS_TARGET
            _, kept = native.density_solve_residuals(
                state.position, idx, state.mass, dynamic, params, **keywords
            )
            native.DENSITY_RESIDUALS_TARGET = saved
            cotangent = jnp.asarray(rng.normal(size=state.position.shape), jnp.float32)
        call = jax.ffi.ffi_call(
            f"compare_{k}",
            (
                jax.ShapeDtypeStruct(state.position.shape, jnp.float32),
                jax.ShapeDtypeStruct(state.mass.shape, jnp.float32),
                jax.ShapeDtypeStruct(params.shape, jnp.float32),
            ),
        )
        calls.append(
            jax.jit(
                lambda y, call=call: call(
                    idx, state.mass, dynamic, params, y, *kept, **attributes
                )[0]
            )
        )
    if args.vjp:
        state = dataclasses.replace(state, position=cotangent)  # what the calls take
    outputs = [jax.block_until_ready(f(state.position)) for f in calls]
    print(
        f"{state.n_particles} particles; largest difference between the variants' outputs: "
        f"{max(float(jnp.max(jnp.abs(o - outputs[0]))) for o in outputs):.3g}"
        + ("" if args.vjp else " m")
    )
    times = [[] for _ in calls]
    for _ in range(args.repeats):
        for k, f in enumerate(calls):
            t0 = time.perf_counter()
            jax.block_until_ready(f(state.position))
            times[k].append(1000 * (time.perf_counter() - t0))
    for path, t in zip(args.libraries, times):
        print(f"{path}: min {min(t):.2f} ms, median {np.median(t):.2f} ms (4 iterations{', VJP' if args.vjp else ''})")


if __name__ == "__main__":
    main()
