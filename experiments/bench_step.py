"""Milliseconds per step of the 3D dam break, compile time apart, and peak memory.

    python experiments/bench_step.py [--sizes 5000 20000 80000] [--steps 20] [--repeats 3]

Each size and neighbour backend runs in its own process (so peak RSS is that run's alone),
one after the other, so their ratio is measured side by side: the built-in
`dam_break` scene with the spacing chosen to give about N fluid particles, float32,
4 iterations, dt 0.005, XSPH 0.01. The column first collapses for --settle untimed steps
(t = 0.25 s by default, so the density error means something); then the timed chunk, the
same compiled `lax.scan` that `jpbf run` uses (steps per chunk = --steps), runs after one
untimed warm-up; the best of --repeats is reported. Writes results/bench_step.json.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import subprocess
import sys
import time
from pathlib import Path

FLUID_VOLUME = 0.4 * 0.8 * 0.6  # the dam_break column, m³


def one(n: int, steps: int, repeats: int, settle: int, backend: str) -> dict:
    import jax
    import jax.numpy as jnp

    import jpbf
    from jpbf import neighbors as nbr

    spacing = (FLUID_VOLUME / n) ** (1 / 3)
    scene = jpbf.load("dam_break", {"particles.spacing": spacing, "solver.iterations": 4,
                                    "solver.neighbor_backend": backend})
    built = jpbf.build(scene, dtype="float32")
    sim = jpbf.Simulator(built.config)
    params, state = built.params, built.state
    # Start from the collapsing column (t = settle·dt), not the resting lattice.
    for frame in sim.frames(params, state, settle, settle):
        pass
    state = jax.tree_util.tree_map(jnp.asarray, frame.state)
    neighbors = sim.allocate(state, frame.neighbor_capacity, frame.cell_capacity or None)
    start = jnp.asarray(0, jnp.int32)

    t0 = time.perf_counter()
    compiled = sim._chunk.lower(params, state, neighbors, start, steps=steps).compile()
    compile_s = time.perf_counter() - t0

    def run_chunk(s, nb):
        out = compiled(params, s, nb, start)
        jax.block_until_ready(out)
        return out

    out = run_chunk(state, neighbors)  # warm-up
    while bool(nbr.overflowed(out[1])):
        neighbors = sim.search.grow(neighbors, state.position, failed=out[1])
        compiled = sim._chunk.lower(params, state, neighbors, start, steps=steps).compile()
        out = run_chunk(state, neighbors)
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = run_chunk(state, neighbors)
        times.append(time.perf_counter() - t0)
    _, final_neighbors, _, (err_mean, err_max), bad = out
    return {
        "particles": int(state.n_particles),
        "backend_neighbors": backend,
        "spacing": spacing,
        "steps_per_chunk": steps,
        "start_step": settle,
        "ms_per_step": 1000 * min(times) / steps,
        "ms_per_step_all": [1000 * t / steps for t in times],
        "compile_s": compile_s,
        "neighbor_capacity": nbr.capacity(neighbors),
        "overflowed": bool(nbr.overflowed(final_neighbors)),
        "density_error_mean": float(err_mean),
        "density_error_max": float(err_max),
        "peak_rss_mib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
        "backend": jax.default_backend(),
    }


def main():
    parser = argparse.ArgumentParser()
    parser.add_argument("--sizes", type=int, nargs="+", default=[5000, 20000, 80000])
    parser.add_argument("--steps", type=int, default=20)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--settle", type=int, default=50, help="untimed steps before timing")
    parser.add_argument("--backends", nargs="+", default=["grid", "jax_md"], help="neighbour backends")
    parser.add_argument("--one", type=int, help=argparse.SUPPRESS)
    parser.add_argument("--out", default=str(Path(__file__).parent / "results" / "bench_step.json"))
    args = parser.parse_args()
    if args.one:
        print(json.dumps(one(args.one, args.steps, args.repeats, args.settle, args.backends[0])))
        return
    rows = []
    for n in args.sizes:
        for backend in args.backends:  # side by side, one size at a time
            steps = max(2, args.steps * 5000 // max(n, 5000)) if n > 5000 else args.steps
            proc = subprocess.run(
                [sys.executable, __file__, "--one", str(n), "--steps", str(steps), "--repeats",
                 str(args.repeats), "--settle", str(args.settle), "--backends", backend],
                capture_output=True, text=True, env=os.environ.copy(),
            )
            if proc.returncode:
                print(proc.stderr, file=sys.stderr)
                raise SystemExit(f"size {n} ({backend}) failed")
            rows.append(json.loads(proc.stdout.strip().splitlines()[-1]))
    print(f"{'particles':>9} {'neighbours':>10} {'ms/step':>9} {'compile s':>9} {'K':>4} {'peak MiB':>9} {'err mean':>9} {'err max':>8}")
    for r in rows:
        print(f"{r['particles']:9d} {r['backend_neighbors']:>10} {r['ms_per_step']:9.1f} {r['compile_s']:9.1f} {r['neighbor_capacity']:4d} "
              f"{r['peak_rss_mib']:9.0f} {r['density_error_mean']:9.4f} {r['density_error_max']:8.4f}")
    meta = {"machine": platform.machine(), "cpus": os.cpu_count(), "python": platform.python_version()}
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_suffix(".tmp")
    tmp.write_text(json.dumps({"meta": meta, "rows": rows}, indent=1))
    tmp.replace(out)
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
