"""Reverse-mode memory against rollout length, for each checkpointing mode.

    python experiments/grad_memory.py [--particles 5000] [--steps 10 50 200]

Reads XLA's own accounting of the compiled gradient (`memory_analysis()`: temporary buffers
plus arguments and outputs), so nothing is run and the figures are exact for this compiler.
The scene is the 3D dam break at about --particles particles, float32, 4 iterations.
Writes results/grad_memory.json.
"""

import argparse
import json
from pathlib import Path

import jax
import jax.numpy as jnp

import jpbf


def compiled_bytes(sim, params, state, neighbors, steps, mode):
    def loss(p):
        final, _ = sim.rollout(p, state, neighbors, steps, checkpoint=mode)
        return jnp.mean(final.position[:, 0])

    compiled = jax.jit(jax.grad(loss)).lower(params).compile()
    m = compiled.memory_analysis()
    return m.temp_size_in_bytes + m.argument_size_in_bytes + m.output_size_in_bytes


def main():
    parser = argparse.ArgumentParser()
    parser.add_argument("--particles", type=int, default=5000)
    parser.add_argument("--steps", type=int, nargs="+", default=[10, 50, 200])
    parser.add_argument("--modes", nargs="+", default=["none", "step", "nested"])
    parser.add_argument("--out", default=str(Path(__file__).parent / "results" / "grad_memory.json"))
    args = parser.parse_args()
    spacing = (0.4 * 0.8 * 0.6 / args.particles) ** (1 / 3)
    built = jpbf.build(jpbf.load("dam_break", {"particles.spacing": spacing}))
    sim = jpbf.Simulator(built.config)
    neighbors = sim.allocate(built.state)
    rows = []
    print(f"{built.state.n_particles} particles; MiB of the compiled gradient per mode")
    print(f"{'steps':>6} " + " ".join(f"{m:>8}" for m in args.modes))
    for steps in args.steps:
        row = {"steps": steps, "particles": built.state.n_particles}
        for mode in args.modes:
            row[mode] = compiled_bytes(sim, built.params, built.state, neighbors, steps,
                                       None if mode == "none" else mode) / 2**20
        rows.append(row)
        print(f"{steps:6d} " + " ".join(f"{row[m]:8.0f}" for m in args.modes), flush=True)
    out = Path(args.out)
    out.parent.mkdir(exist_ok=True)
    out.write_text(json.dumps(rows, indent=1))


if __name__ == "__main__":
    main()
