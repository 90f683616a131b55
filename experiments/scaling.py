"""Milliseconds per step against particle count (the benchmark dam break), with a log-log plot.

    python experiments/scaling.py [--sizes 5000 10000 20000 50000 100000] [--backend auto]
                                  [--settle 20] [--repeats 2] [--steps-budget 200000]

Each size: the block of bench_step.tank_scene seeded at the spacing that gives about N
particles, --settle untimed steps from rest, then a compiled chunk timed --repeats times
(best kept) with about --steps-budget / N steps (at least 2). One process for all sizes (one
compilation per size). Writes results/scaling.json and results/scaling.png, with the fitted
slope of log(ms) against log(N): 1 is linear.

The default stops at 100k: on the shared 2-core machine a 200k step takes seconds, and the
settle steps alone then take minutes (pass --sizes ... 200000 to include it).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

from provenance import provenance

HERE = Path(__file__).resolve().parent


def measure(n: int, backend: str, settle: int, repeats: int, budget: int) -> dict:
    import jax
    import jax.numpy as jnp

    import jpbf
    from jpbf.physics import neighbors as nbr

    sys.path.insert(0, str(HERE))
    from bench_step import _time_chunk, spacing_for, tank_scene

    from jpbf.physics import solver

    built = jpbf.build(tank_scene(spacing_for(n), backend), dtype="float32")
    sim = jpbf.Simulator(built.config)
    state, capacity = built.state, None
    if settle:
        for frame in sim.frames(built.params, built.state, settle, settle):
            pass
        state, capacity = jax.tree_util.tree_map(jnp.asarray, frame.state), frame.neighbor_capacity
    steps = max(2, budget // state.n_particles)
    neighbors = sim.allocate(state, capacity)
    compile_s, best, all_ms, _, neighbors = _time_chunk(
        sim, built.params, state, neighbors, steps, repeats
    )
    return {
        "requested": n,
        "particles": int(state.n_particles),
        "backend_neighbors": nbr.resolve_backend(backend),
        "backend_pairs": solver.resolve_pair_backend(built.config.pair_backend),
        "steps": steps,
        "ms_per_step": best,
        "ms_per_step_all": all_ms,
        "compile_s": compile_s,
        "neighbor_capacity": nbr.capacity(neighbors),
        "device": jax.default_backend(),
        "device_kind": jax.devices()[0].device_kind,
        # The device allocator's high-water mark so far (GPU; None where it keeps none).
        "device_peak_bytes": (jax.devices()[0].memory_stats() or {}).get("peak_bytes_in_use"),
    }


def plot(rows, path: Path, slope: float):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    n = np.array([r["particles"] for r in rows], float)
    ms = np.array([r["ms_per_step"] for r in rows])
    fig, ax = plt.subplots(figsize=(5, 4))
    pairs = rows[0].get("backend_pairs", "jax")
    ax.loglog(n, ms, "o-", label=f"jpbf ({rows[0]['backend_neighbors']} neighbours, {pairs} pairs)")
    ax.loglog(n, ms[0] * n / n[0], "k--", lw=0.8, label="linear")
    ax.set_xlabel("particles")
    ax.set_ylabel("ms per step")
    kind = rows[0].get("device_kind", rows[0]["device"])
    ax.set_title(
        f"3D dam break, {kind}, {time.strftime('%Y-%m-%d')}, slope {slope:.2f}", fontsize=9
    )
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=120)


def main():
    parser = argparse.ArgumentParser()
    parser.add_argument("--sizes", type=int, nargs="+", default=[5000, 10000, 20000, 50000, 100000])
    parser.add_argument("--backend", default="auto")
    parser.add_argument("--settle", type=int, default=20)
    parser.add_argument("--repeats", type=int, default=2)
    parser.add_argument(
        "--steps-budget", type=int, default=200000, help="particle-steps per timed chunk"
    )
    parser.add_argument("--out", default=str(HERE / "results" / "scaling"))
    args = parser.parse_args()
    import numpy as np

    rows = []
    for n in args.sizes:
        t0 = time.perf_counter()
        rows.append(measure(n, args.backend, args.settle, args.repeats, args.steps_budget))
        r = rows[-1]
        peak = r["device_peak_bytes"]
        print(
            f"{r['particles']:8d} particles  {r['ms_per_step']:9.1f} ms/step  "
            f"compile {r['compile_s']:.1f} s  K {r['neighbor_capacity']}  "
            + (f"peak {peak / 2**20:.0f} MiB  " if peak else "")
            + f"({time.perf_counter() - t0:.0f} s)",
            flush=True,
        )
    n = np.array([r["particles"] for r in rows], float)
    slope = (
        float(np.polyfit(np.log(n), np.log([r["ms_per_step"] for r in rows]), 1)[0])
        if len(rows) > 1
        else float("nan")
    )
    print(f"log-log slope {slope:.2f} (1 = linear)")
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.with_suffix(".json").write_text(
        json.dumps(
            {
                "meta": {
                    "provenance": provenance(),
                    "date": time.strftime("%Y-%m-%d"),
                    "command": " ".join(sys.argv),
                    "cpus": os.cpu_count(),
                    "settle_steps": args.settle,
                    "slope": slope,
                },
                "rows": rows,
            },
            indent=1,
        )
    )
    plot(rows, out.with_suffix(".png"), slope)
    print(f"wrote {out.with_suffix('.json')} and {out.with_suffix('.png')}")


if __name__ == "__main__":
    main()
