"""Where an implicit container's compiled step goes, operation by operation: the chunk of
`--steps` steps from the seed (or from the implicit run's state after `--start` steps), of
the scene and of the same fluid in a plain box, traced by `jax.profiler` (`--runs` runs after
warm-ups), each operation's time summed over the runs' complete loops and divided by their
steps; a compiled call is named by its target.

    python experiments/body_ops.py [--scene bunny_container] [--steps 20] [--runs 8] [--start 0]

Writes results/body_ops_<scene>.json (with `--start`, body_ops_<scene>_from_<start>.json).
"""

from __future__ import annotations

import argparse
import collections
import dataclasses
import gzip
import json
import re
import shutil
import tempfile
from pathlib import Path

import boundaries
import jax
from provenance import provenance

from jpbf.simulate.rollout import Simulator

RESULTS = Path(__file__).parent / "results"


def op_times(built, steps: int, runs: int, state=None) -> dict:
    """{operation: µs a step} of the compiled chunk from `state` (default the seed), the loop
    itself as "step"."""
    state = built.state if state is None else state
    sim = Simulator(built.config)
    neighbors = sim.allocate_run(state)
    chunk = jax.jit(lambda p, s, n: sim.rollout(p, s, n, steps, checkpoint=False))
    arguments = (built.params, state, neighbors)
    for _ in range(3):
        jax.block_until_ready(chunk(*arguments))
    hlo = chunk.lower(*arguments).compile().as_text()
    targets = dict(re.findall(r"%(\S+) = .*?custom_call_target=\"(\w+)\"", hlo))
    folder = Path(tempfile.mkdtemp())
    try:
        jax.profiler.start_trace(str(folder), create_perfetto_trace=True)
        for _ in range(runs):
            jax.block_until_ready(chunk(*arguments))
        jax.profiler.stop_trace()
        trace = next(folder.rglob("*.trace.json.gz"))
        events = [e for e in json.load(gzip.open(trace))["traceEvents"] if e.get("ph") == "X"]
    finally:
        shutil.rmtree(folder, ignore_errors=True)
    # The first loops a trace holds may have begun before it: only complete ones count.
    loops = sorted((e["ts"], e["ts"] + e["dur"]) for e in events if e["name"].startswith("while"))
    loops = loops[2:]
    total = collections.Counter()
    for e in events:
        a, b = e["ts"], e["ts"] + e["dur"]
        name = e["name"]
        if name.startswith(("ThunkExecutor", "end:")):
            continue
        if any(lo <= a and b <= hi for lo, hi in loops):
            key = "step" if name.startswith("while") else targets.get(name, name)
            total[key] += e["dur"]
    per_step = len(loops) * steps
    return {k: round(v / per_step, 1) for k, v in total.most_common() if v / per_step >= 1.0}


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scene", default="bunny_container")
    parser.add_argument("--steps", type=int, default=20)
    parser.add_argument("--runs", type=int, default=8)
    parser.add_argument("--start", type=int, default=0)
    args = parser.parse_args()
    extra = {"steps": max(args.start, 1), "output.save_every": max(args.start, 1)}
    implicit = boundaries.build(boundaries.scene_of(args.scene, "implicit", extra))
    state = implicit.state
    if args.start:
        frames = boundaries.simulator_for(implicit.config).frames(
            implicit.params, implicit.state, args.start, args.start
        )
        state = list(frames)[-1].state
    result = {
        "provenance": provenance(),
        "steps": args.steps,
        "runs": args.runs,
        "start": args.start,
    }
    plain = boundaries.plain_box(implicit)
    starts = {"implicit": state, "plain box": dataclasses.replace(state, leaks=None)}
    for label, built in (("implicit", implicit), ("plain box", plain)):
        result[label] = op_times(built, args.steps, args.runs, starts[label])
        print(f"{label}: " + ", ".join(f"{k} {v}" for k, v in result[label].items()))
    suffix = f"_from_{args.start}" if args.start else ""
    out = RESULTS / f"body_ops_{args.scene}{suffix}.json"
    out.write_text(json.dumps(result, indent=1) + "\n")
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
