"""`jpbf run` end to end against its own compiled step, side by side in one process.

    python experiments/bench_run.py [--particles 10000] [--save-every 1 5 20 100]
                                    [--steps 200] [--repeats 3] [--out FILE]

The benchmark dam break of experiments/bench_step.py (`tank_scene`), from rest, float32.
For each save_every: `jpbf.run` (what `jpbf run` calls: HDF5 frames, diagnostics, leak
counts) of 20 + --steps steps minus a run of 20 steps, so compilation and the first frames
cancel and what is left is what a user waits for per step, neighbour growth included.
Beside it, the compiled step: `Simulator.chunk` (the plain `lax.scan` of steps and one
frame check), over the same --steps steps from the state after 20, with lists sized
beforehand so that nothing overflows, timed just before and just after each repeat (the
better of the two). Each repeat's ratio is its run's time per step (long run minus short)
over that compiled step; the median of --repeats is reported (the machine's speed drifts by
up to 2x within minutes, so a best-of over minutes compares moments, not programs). The
same chunk is also timed with lists of the capacity a run starts with (`allocate_run`'s
headroom): `headroom_ratio` is that over the chunk on lists sized to fit, what the spare
slots alone cost. Writes results/bench_run_<particles>.json.
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
import tempfile
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

import jpbf
from jpbf.physics import neighbors as nbr

sys.path.insert(0, str(Path(__file__).parent))
from bench_step import spacing_for, tank_scene  # noqa: E402
from provenance import provenance  # noqa: E402

RESULTS = Path(__file__).parent / "results"
LEAD = 20


def run_seconds(scene, steps, save_every, folder):
    scene = scene.with_overrides({"steps": steps, "output.save_every": save_every})
    t0 = time.perf_counter()
    summary = jpbf.run(scene, folder / f"run_{steps}_{save_every}.h5", force=True, progress=False)
    return time.perf_counter() - t0, summary


def compiled_step(scene, steps, headroom=False):
    """A function timing one run of the compiled chunk of `steps` steps (ms per step), and
    the capacity of its lists: sized to fit those steps, or with `headroom` the larger of
    that and what a run allocates on the scene's initial state (`allocate_run`)."""
    built = jpbf.build(scene, dtype="float32")
    sim = jpbf.simulator_for(built.config)
    frame = list(sim.frames(built.params, built.state, LEAD, LEAD))[-1]
    state = jax.tree_util.tree_map(jnp.asarray, frame.state)
    neighbors = sim.allocate_for(built.params, state, steps)
    if headroom:
        slots = max(nbr.capacity(neighbors), nbr.capacity(sim.allocate_run(built.state)))
        neighbors = sim.allocate(state, slots, nbr.cell_capacity(neighbors) or None)
    first = jnp.asarray(LEAD, jnp.int32)
    compiled = sim._chunk.lower(built.params, state, neighbors, first, steps=steps).compile()
    out = jax.block_until_ready(compiled(built.params, state, neighbors, first))
    assert not bool(nbr.overflowed(out[1]))

    def time_once():
        t0 = time.perf_counter()
        jax.block_until_ready(compiled(built.params, state, neighbors, first))
        return 1000 * (time.perf_counter() - t0) / steps

    return time_once, nbr.capacity(neighbors)


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--particles", type=int, default=10000)
    parser.add_argument("--save-every", type=int, nargs="+", default=[1, 5, 20, 100])
    parser.add_argument("--steps", type=int, default=200)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--out", type=Path, help="default: results/bench_run_<particles>.json")
    args = parser.parse_args()
    scene = tank_scene(spacing_for(args.particles))
    time_compiled, capacity = compiled_step(scene, args.steps)
    time_roomy, run_capacity = compiled_step(scene, args.steps, headroom=True)
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for save_every in args.save_every:
            # Compile both chunk lengths the timed runs use: the short run's (min(save_every,
            # LEAD) steps) and the long one's (min(save_every, LEAD + steps)).
            run_seconds(scene, LEAD, save_every, Path(tmp))
            run_seconds(scene, LEAD + save_every, save_every, Path(tmp))
            ratios, run_ms, step_ms, headroom = [], [], [], []
            for _ in range(args.repeats):
                # The machine's speed drifts by up to 2x within minutes: each repeat's run is
                # set against the compiled step timed just before and just after it.
                before, roomy_before = time_compiled(), time_roomy()
                short = run_seconds(scene, LEAD, save_every, Path(tmp))[0]
                long, summary = run_seconds(scene, LEAD + args.steps, save_every, Path(tmp))
                step = min(before, time_compiled())
                roomy = min(roomy_before, time_roomy())
                run = 1000 * (long - short) / args.steps
                ratios.append(run / step)
                run_ms.append(run)
                step_ms.append(step)
                headroom.append(roomy / step)
            row = {
                "save_every": save_every,
                "ratio_median": float(np.median(ratios)),
                "ratios": ratios,
                "run_ms_per_step": run_ms,
                "compiled_ms_per_step": step_ms,
                "headroom_ratio_median": float(np.median(headroom)),
                "headroom_ratios": headroom,
                "reallocations": summary.reallocations,
                "particles": summary.particles,
            }
            rows.append(row)
            print(
                f"save_every {save_every:4d}: {row['ratio_median']:.2f}x the compiled step "
                f"(median of {args.repeats}: {', '.join(f'{r:.2f}' for r in ratios)}; "
                f"run {min(run_ms):.2f}, step {min(step_ms):.2f} ms at best), "
                f"{row['reallocations']} re-allocations; the step on the run's "
                f"{run_capacity} slots: {row['headroom_ratio_median']:.2f}x",
                flush=True,
            )
    report = {
        "provenance": provenance(),
        "date": time.strftime("%Y-%m-%d"),
        "machine": f"{platform.machine()}, {jax.device_count()} device(s), "
        f"{len(__import__('os').sched_getaffinity(0))} cores",
        "steps": args.steps,
        "compiled_capacity": capacity,
        "run_capacity": run_capacity,
        "rows": rows,
    }
    out = args.out or RESULTS / f"bench_run_{args.particles}.json"
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(report, indent=1))
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
