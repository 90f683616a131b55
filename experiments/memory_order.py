"""Does the particles' order in memory change the cost of a step? The same settled state of
the benchmark dam break in three orders: as seeded (a lattice, x fastest), sorted along a Morton
curve of kernel-radius cells, and random.

    python experiments/memory_order.py [--spacing 0.0294117647] [--steps 10] [--repeats 3]

Prints ms per step of an un-checkpointed `rollout` of --steps steps, best of --repeats.
"""

import argparse
import dataclasses
import time

import jax
import jax.numpy as jnp
import numpy as np
from bench_step import tank_scene

import jpbf


def morton_order(position, h):
    """Indices that sort particles along a Morton (Z-order) curve of cells of size h."""
    cell = np.floor(np.asarray(position) / h).astype(np.int64)
    cell -= cell.min(0)

    def spread(x):  # put bit b of x at bit 3b
        out = np.zeros_like(x)
        for b in range(21):
            out |= ((x >> b) & 1) << (3 * b)
        return out

    key = spread(cell[:, 0]) | (spread(cell[:, 1]) << 1) | (spread(cell[:, 2]) << 2)
    return np.argsort(key, kind="stable")


def permuted(state, order):
    o = jnp.asarray(order)
    return dataclasses.replace(
        state,
        position=state.position[o],
        velocity=state.velocity[o],
        mass=state.mass[o],
        static=state.static[o],
    )


def main():
    parser = argparse.ArgumentParser()
    parser.add_argument("--spacing", type=float, default=1 / 34)
    parser.add_argument("--steps", type=int, default=10)
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()
    built = jpbf.build(tank_scene(args.spacing))
    sim = jpbf.Simulator(built.config)
    state = built.state
    for frame in sim.frames(built.params, state, 50, 50):  # settle: t = 0.25 s
        state = jax.tree_util.tree_map(jnp.asarray, frame.state)
    n = state.n_particles
    orders = {
        "as seeded": np.arange(n),
        "Morton": morton_order(state.position, built.config.kernel_radius),
        "random": np.random.default_rng(0).permutation(n),
    }
    run = jax.jit(lambda p, s, nb: sim.rollout(p, s, nb, args.steps, checkpoint=None))
    print(f"{n} particles")
    for name, order in orders.items():
        s = permuted(state, order)
        neighbors = sim.allocate(s)
        jax.block_until_ready(run(built.params, s, neighbors))
        best = np.inf
        for _ in range(args.repeats):
            t0 = time.perf_counter()
            jax.block_until_ready(run(built.params, s, neighbors))
            best = min(best, time.perf_counter() - t0)
        print(f"{name:>10}: {1e3 * best / args.steps:7.1f} ms/step", flush=True)


if __name__ == "__main__":
    main()
