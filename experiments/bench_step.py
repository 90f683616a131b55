"""Milliseconds per step of the benchmark 3D dam break for each neighbour and pair backend,
side by side.

    python experiments/bench_step.py [--spacings 0.05 0.0294117647]
                                     [--backends native:native native:jax grid:jax jax_md:jax]
                                     [--steps 20] [--repeats 3] [--settle 50] [--profile]

The scene (`tank_scene`): tank 3 × 2 × 1 m, a fluid block 1 × 1.25 × 1 m in a corner
(10 000 particles at spacing 0.05, 48 552 at 1/34), h = 2 × spacing, dt 0.005, 4 iterations,
XSPH 0.01, s_corr on (jpbf's defaults), float32. The block first collapses for --settle untimed
steps (t = 0.25 s by default, so the density error means something) on the fastest backend;
that state is shared by every backend. Each backend then runs in its own process (so peak RSS
is that run's alone), one after the other: the same compiled `lax.scan` chunk that `jpbf run`
uses (--steps steps, ending with one density diagnostic), one untimed warm-up, best of
--repeats. Compile time is measured apart.

--profile also times, inside the same compiled chunk, the step without constraint iterations,
and without iterations and with the neighbour list frozen (no search), which splits a step
into the 4 constraint iterations, the search, and the rest (prediction, XSPH, bookkeeping).

Writes results/bench_step.json.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import platform
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from provenance import provenance

TANK = (3.0, 2.0, 1.0)
BLOCK = (1.0, 1.25, 1.0)  # 20 × 25 × 20 = 10 000 particles at spacing 0.05


def tank_scene(spacing: float, backend: str = "auto", iterations: int = 4, pairs: str = "auto"):
    """The benchmark dam break at `spacing` (a jpbf Scene); `backend` names the neighbour backend,
    `pairs` the pair backend of the constraint iterations and XSPH."""
    import jpbf

    return jpbf.validate(
        {
            "name": "tank_dam_break",
            "dim": 3,
            "steps": 200,
            "domain": {"min": [0.0, 0.0, 0.0], "max": list(TANK)},
            "particles": {"spacing": spacing},
            "fluid": [{"name": "block", "min": [0.0, 0.0, 0.0], "max": list(BLOCK)}],
            "solver": {
                "dt": 0.005,
                "iterations": iterations,
                "neighbor_backend": backend,
                "pair_backend": pairs,
            },
            "physics": {"viscosity": 0.01},
        }
    )


def native_build() -> str | None:
    """Which build of jpbf's compiled kernels this machine loads ("baseline", "avx2")."""
    from jpbf import native

    return native.build()


def spacing_for(n: int) -> float:
    """The spacing that seeds about n particles in the block."""
    volume = BLOCK[0] * BLOCK[1] * BLOCK[2]
    return (volume / n) ** (1 / 3)


class FrozenSearch:
    """A search whose update keeps the list it is given: a step without neighbour search."""

    def __init__(self, search):
        self.search = search

    def update(self, neighbors, position):
        return neighbors

    def __getattr__(self, name):  # allocate, grow: the wrapped search's
        return getattr(self.search, name)


def settled_state(spacing: float, settle: int, path: Path):
    """Run `settle` steps on the default backend and save the state (positions, velocities)."""
    import jax.numpy as jnp
    import numpy as np

    import jpbf

    built = jpbf.build(tank_scene(spacing), dtype="float32")
    sim = jpbf.Simulator(built.config)
    frame = None
    for frame in sim.frames(built.params, built.state, settle, settle):
        pass
    state = frame.state if frame is not None else built.state
    np.savez(
        path,
        position=np.asarray(state.position),
        velocity=np.asarray(state.velocity),
        capacity=frame.neighbor_capacity if frame else 0,
    )
    return jnp.asarray(state.position)


def _time_chunk(sim, params, state, neighbors, steps, repeats):
    """(compile s, best ms per step, all ms per step, last output) of one compiled chunk."""
    import jax
    import jax.numpy as jnp

    from jpbf.physics import neighbors as nbr

    start = jnp.asarray(0, jnp.int32)
    t0 = time.perf_counter()
    compiled = sim._chunk.lower(params, state, neighbors, start, steps=steps).compile()
    compile_s = time.perf_counter() - t0

    def run(nb):
        out = compiled(params, state, nb, start)
        jax.block_until_ready(out)
        return out

    out = run(neighbors)  # warm-up
    while bool(nbr.overflowed(out[1])):
        neighbors = sim.search.grow(neighbors, state.position, failed=out[1])
        compiled = sim._chunk.lower(params, state, neighbors, start, steps=steps).compile()
        out = run(neighbors)
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = run(neighbors)
        times.append(time.perf_counter() - t0)
    per_step = [1000 * t / steps for t in times]
    return compile_s, min(per_step), per_step, out, neighbors


def _split(combination: str):
    """ "native:jax" → ("native", "jax"); a bare neighbour backend keeps the default pairs."""
    neighbors, _, pairs = combination.partition(":")
    return neighbors, pairs or "auto"


def one(
    spacing: float, steps: int, repeats: int, combination: str, state_path: Path, profile: bool
) -> dict:
    import jax
    import jax.numpy as jnp
    import numpy as np

    import jpbf
    from jpbf.physics import neighbors as nbr
    from jpbf.physics import solver

    backend, pairs = _split(combination)
    built = jpbf.build(tank_scene(spacing, backend, pairs=pairs), dtype="float32")
    saved = np.load(state_path)
    state = dataclasses.replace(
        built.state,
        position=jnp.asarray(saved["position"]),
        velocity=jnp.asarray(saved["velocity"]),
    )
    params = built.params
    sim = jpbf.Simulator(built.config)
    neighbors = sim.allocate(state, int(saved["capacity"]) or None)
    compile_s, best, all_ms, out, neighbors = _time_chunk(
        sim, params, state, neighbors, steps, repeats
    )
    _, final_neighbors, _, checks, _ = out
    row = {
        "particles": int(state.n_particles),
        "backend_neighbors": nbr.resolve_backend(backend),
        "backend_pairs": solver.resolve_pair_backend(pairs),
        "spacing": spacing,
        "steps_per_chunk": steps,
        "ms_per_step": best,
        "ms_per_step_all": all_ms,
        "compile_s": compile_s,
        "neighbor_capacity": nbr.capacity(neighbors),
        "overflowed": bool(nbr.overflowed(final_neighbors)),
        "density_error_mean": float(checks.density_error_mean),
        "density_error_max": float(checks.density_error_max),
        "peak_rss_mib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
        "backend": jax.default_backend(),
    }
    if profile:
        # Drop the iterations first (search and the rest remain), then also freeze the list
        # (only the rest remains). Freezing with the iterations on would time passes over a
        # stale list, which the full step never does.
        bare_config = dataclasses.replace(built.config, iterations=0)
        bare = jpbf.Simulator(bare_config)
        _, row["ms_no_iterations"], _, _, _ = _time_chunk(
            bare, params, state, neighbors, steps, repeats
        )
        bare = jpbf.Simulator(bare_config)  # a fresh one: the chunk compiled above keeps its search
        bare.search = FrozenSearch(bare.search)
        _, row["ms_no_iterations_no_search"], _, _, _ = _time_chunk(
            bare, params, state, neighbors, steps, repeats
        )
    return row


def _run_one(args, spacing, steps, backend, state_path):
    command = [
        sys.executable,
        __file__,
        "--one",
        repr(spacing),
        "--steps",
        str(steps),
        "--repeats",
        str(args.repeats),
        "--backends",
        backend,
        "--state",
        str(state_path),
    ]
    if args.profile:
        command.append("--profile")
    proc = subprocess.run(command, capture_output=True, text=True, env=os.environ.copy())
    if proc.returncode:
        print(proc.stderr, file=sys.stderr)
        raise SystemExit(f"spacing {spacing} ({backend}) failed")
    return json.loads(proc.stdout.strip().splitlines()[-1])


def print_rows(rows):
    print(
        f"{'particles':>9} {'neighbours':>10} {'pairs':>6} {'ms/step':>8} {'compile s':>9} "
        f"{'K':>4} "
        f"{'peak MiB':>8} {'err mean':>8} {'err max':>8} {'no iter':>8} {'no iter, no search':>18}"
    )
    for r in rows:
        extra = (
            f" {r['ms_no_iterations']:8.1f} {r['ms_no_iterations_no_search']:18.1f}"
            if "ms_no_iterations" in r
            else ""
        )
        print(
            f"{r['particles']:9d} {r['backend_neighbors']:>10} {r.get('backend_pairs', 'jax'):>6} "
            f"{r['ms_per_step']:8.1f} "
            f"{r['compile_s']:9.1f} {r['neighbor_capacity']:4d} {r['peak_rss_mib']:8.0f} "
            f"{r['density_error_mean']:8.4f} {r['density_error_max']:8.4f}{extra}"
        )


def main():
    parser = argparse.ArgumentParser()
    parser.add_argument("--spacings", type=float, nargs="+", default=[0.05, 1 / 34])
    parser.add_argument(
        "--steps",
        type=int,
        default=20,
        help="steps per timed chunk at 10k (scaled down as 1/N above)",
    )
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--settle", type=int, default=50, help="untimed steps before timing")
    parser.add_argument(
        "--backends",
        nargs="+",
        default=["native:native", "native:jax", "grid:jax", "jax_md:jax"],
        help="neighbour backend[:pair backend] combinations, side by side",
    )
    parser.add_argument(
        "--profile", action="store_true", help="also time without search/iterations"
    )
    parser.add_argument("--one", type=float, help=argparse.SUPPRESS)
    parser.add_argument("--state", help=argparse.SUPPRESS)
    parser.add_argument("--out", default=str(Path(__file__).parent / "results" / "bench_step.json"))
    args = parser.parse_args()
    if args.one:
        print(
            json.dumps(
                one(
                    args.one,
                    args.steps,
                    args.repeats,
                    args.backends[0],
                    Path(args.state),
                    args.profile,
                )
            )
        )
        return
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for spacing in args.spacings:
            state_path = Path(tmp) / f"settled_{spacing:.6f}.npz"
            subprocess.run(
                [
                    sys.executable,
                    "-c",
                    "import sys; sys.path.insert(0, sys.argv[1]); "
                    "import bench_step as b; from pathlib import Path; "
                    "b.settled_state(float(sys.argv[2]), int(sys.argv[3]), Path(sys.argv[4]))",
                    str(Path(__file__).parent),
                    repr(spacing),
                    str(args.settle),
                    str(state_path),
                ],
                check=True,
            )
            n_estimate = BLOCK[0] * BLOCK[1] * BLOCK[2] / spacing**3
            steps = max(2, int(args.steps * 10000 / max(n_estimate, 10000)))
            for backend in args.backends:  # side by side, one size at a time
                rows.append(_run_one(args, spacing, steps, backend, state_path))
    print_rows(rows)
    meta = {
        "provenance": provenance(),
        "machine": platform.machine(),
        "cpus": os.cpu_count(),
        "native_build": native_build(),
        "python": platform.python_version(),
        "settle_steps": args.settle,
        "scene": "tank 3x2x1 m, block 1x1.25x1 m, h = 2 spacing",
    }
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_suffix(".tmp")
    tmp.write_text(json.dumps({"meta": meta, "rows": rows}, indent=1))
    tmp.replace(out)
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
