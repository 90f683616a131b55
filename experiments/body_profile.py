"""Where an implicit container's compiled step goes: the chunk of `--steps` steps with parts
of the bodies' work switched off (the leak count, the push out after the passes, the planes'
terms in the passes) or ungated (the push out and the leak test reading every particle, not
only those the trace's floor leaves in reach), against the same fluid in a plain box. Every
variant is compiled first (each traced with its part replaced), then timed in `--rounds`
interleaved rounds.

    python experiments/body_profile.py [--scene bunny_container] [--steps 40] [--rounds 7]

Writes results/body_profile_<scene>.json.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import boundaries
import jax
import jax.numpy as jnp
import numpy as np
from provenance import provenance

from jpbf.physics import bodies, solver
from jpbf.simulate.rollout import Simulator

RESULTS = Path(__file__).parent / "results"
ORIGINAL = (bodies.leak_mask, bodies.project_out, solver._native_body_passes, bodies.gated)


def _no_leaks(params, state, new_position, config, reach=None):
    return jnp.zeros(new_position.shape[0], bool)


def _no_push(params, state, position, config, rounds=2, reach=None):
    return position


def _plain_passes(config, x, idx, mass, dynamic, params, planes):
    return solver._native_density_passes(config, x, idx, mass, dynamic, params)


def _ungated(body, config):
    return False


def compiled(built, steps, leaks=True, push=True, plane_terms=True, floors=True):
    """The compiled chunk, traced with the parts switched off that are False."""
    bodies.leak_mask = ORIGINAL[0] if leaks else _no_leaks
    bodies.project_out = ORIGINAL[1] if push else _no_push
    solver._native_body_passes = ORIGINAL[2] if plane_terms else _plain_passes
    bodies.gated = ORIGINAL[3] if floors else _ungated
    try:
        sim = Simulator(built.config)
        neighbors = sim.allocate_run(built.state)
        chunk = jax.jit(lambda p, s, n: sim.rollout(p, s, n, steps, checkpoint=False))
        jax.block_until_ready(chunk(built.params, built.state, neighbors))
    finally:
        bodies.leak_mask, bodies.project_out, solver._native_body_passes, bodies.gated = ORIGINAL
    return lambda: jax.block_until_ready(chunk(built.params, built.state, neighbors))


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scene", default="bunny_container")
    parser.add_argument("--steps", type=int, default=40)
    parser.add_argument("--rounds", type=int, default=7)
    args = parser.parse_args()
    implicit = boundaries.build(boundaries.scene_of(args.scene, "implicit", {"steps": 20}))
    plain = boundaries.plain_box(implicit)
    steps = args.steps
    variants = {
        "plain box": compiled(plain, steps),
        "implicit": compiled(implicit, steps),
        "without the trace's floors": compiled(implicit, steps, floors=False),
        "no leak count": compiled(implicit, steps, leaks=False),
        "no push after the passes": compiled(implicit, steps, push=False),
        "no planes' terms in the passes": compiled(implicit, steps, plane_terms=False),
        "none of the three": compiled(implicit, steps, False, False, False),
    }
    times = {k: [] for k in variants}
    for _ in range(args.rounds):
        for label, run in variants.items():
            start = time.perf_counter()
            run()
            times[label].append(1e3 * (time.perf_counter() - start) / steps)
    base = min(times["plain box"])
    rows = []
    for label, ms in times.items():
        rows.append(
            dict(
                variant=label,
                best_ms=min(ms),
                median_ms=float(np.median(ms)),
                over_plain=min(ms) / base,
                ms=ms,
            )
        )
        print(f"{label:32s} best {min(ms):6.2f}  median {np.median(ms):6.2f} ms/step  "
              f"({min(ms) / base:.2f}x the plain box)")  # fmt: skip
    out = RESULTS / f"body_profile_{args.scene}.json"
    out.write_text(json.dumps({"provenance": provenance(), "rows": rows}, indent=1))
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
